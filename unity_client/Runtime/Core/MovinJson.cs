// A small JSON reader: enough for the stream's messages, with errors that say where.
using System;
using System.Collections.Generic;
using System.Globalization;
using System.Text;

namespace Movin.Client.Core
{
    public enum JsonKind { Null, Bool, Number, String, Array, Object }

    /// One parsed JSON value. Objects keep their keys in document order.
    public sealed class JsonValue
    {
        public JsonKind Kind { get; private set; }
        public bool Bool { get; private set; }
        public double Number { get; private set; }
        public string String { get; private set; }
        public List<JsonValue> Items { get; private set; }
        public List<KeyValuePair<string, JsonValue>> Members { get; private set; }

        public static readonly JsonValue NullValue = new JsonValue { Kind = JsonKind.Null };
        public static readonly JsonValue True = new JsonValue { Kind = JsonKind.Bool, Bool = true };
        public static readonly JsonValue False = new JsonValue { Kind = JsonKind.Bool, Bool = false };

        public static JsonValue FromNumber(double v) { return new JsonValue { Kind = JsonKind.Number, Number = v }; }
        public static JsonValue FromString(string s) { return new JsonValue { Kind = JsonKind.String, String = s }; }
        public static JsonValue NewArray() { return new JsonValue { Kind = JsonKind.Array, Items = new List<JsonValue>() }; }
        public static JsonValue NewObject()
        {
            return new JsonValue { Kind = JsonKind.Object, Members = new List<KeyValuePair<string, JsonValue>>() };
        }

        /// The member called key, or null when absent (or when this is not an object).
        public JsonValue Get(string key)
        {
            if (Kind != JsonKind.Object) return null;
            for (int i = 0; i < Members.Count; i++)
                if (Members[i].Key == key) return Members[i].Value;
            return null;
        }

        public int Count { get { return Kind == JsonKind.Array ? Items.Count : Kind == JsonKind.Object ? Members.Count : 0; } }

        public JsonValue this[int i] { get { return Items[i]; } }

        public override string ToString()
        {
            switch (Kind)
            {
                case JsonKind.Null: return "null";
                case JsonKind.Bool: return Bool ? "true" : "false";
                case JsonKind.Number: return Number.ToString("R", CultureInfo.InvariantCulture);
                case JsonKind.String: return "\"" + String + "\"";
                case JsonKind.Array: return "array[" + Items.Count + "]";
                default: return "object{" + Members.Count + "}";
            }
        }
    }

    public sealed class JsonParseException : FormatException
    {
        public JsonParseException(string message) : base(message) { }
    }

    /// Parses JSON text (RFC 8259; also NaN/Infinity are refused, as the stream never sends them).
    public sealed class MovinJson
    {
        const int MaxDepth = 64;
        readonly string _text;
        int _at;

        MovinJson(string text) { _text = text; }

        /// A double as text that parses back to the same double everywhere. G17 always round-trips;
        /// "R" does not on .NET Framework / Mono (which prints 1797202585.8101301 as
        /// "1797202585.81013" and, wrongly, parses that back to the same double, so a parse-back
        /// check cannot catch it).
        public static string FormatDouble(double v) { return v.ToString("G17", CultureInfo.InvariantCulture); }

        public static JsonValue Parse(string text)
        {
            if (text == null) throw new JsonParseException("bad JSON: null text");
            var p = new MovinJson(text);
            p.SkipSpace();
            var v = p.ReadValue(0);
            p.SkipSpace();
            if (p._at != text.Length) throw p.Error("unexpected text after the value");
            return v;
        }

        JsonParseException Error(string what)
        {
            return new JsonParseException("bad JSON at char " + _at + ": " + what);
        }

        void SkipSpace()
        {
            while (_at < _text.Length)
            {
                char c = _text[_at];
                if (c == ' ' || c == '\t' || c == '\n' || c == '\r') _at++;
                else break;
            }
        }

        JsonValue ReadValue(int depth)
        {
            if (depth > MaxDepth) throw Error("nested deeper than " + MaxDepth);
            if (_at >= _text.Length) throw Error("unexpected end of text");
            char c = _text[_at];
            switch (c)
            {
                case '{': return ReadObject(depth);
                case '[': return ReadArray(depth);
                case '"': return JsonValue.FromString(ReadString());
                case 't': Expect("true"); return JsonValue.True;
                case 'f': Expect("false"); return JsonValue.False;
                case 'n': Expect("null"); return JsonValue.NullValue;
                default:
                    if (c == '-' || (c >= '0' && c <= '9')) return ReadNumber();
                    throw Error("unexpected character '" + c + "'");
            }
        }

        void Expect(string word)
        {
            if (string.CompareOrdinal(_text, _at, word, 0, word.Length) != 0) throw Error("expected " + word);
            _at += word.Length;
        }

        JsonValue ReadObject(int depth)
        {
            var obj = JsonValue.NewObject();
            _at++; // {
            SkipSpace();
            if (_at < _text.Length && _text[_at] == '}') { _at++; return obj; }
            while (true)
            {
                SkipSpace();
                if (_at >= _text.Length || _text[_at] != '"') throw Error("expected a string key");
                string key = ReadString();
                SkipSpace();
                if (_at >= _text.Length || _text[_at] != ':') throw Error("expected ':' after key \"" + key + "\"");
                _at++;
                SkipSpace();
                obj.Members.Add(new KeyValuePair<string, JsonValue>(key, ReadValue(depth + 1)));
                SkipSpace();
                if (_at >= _text.Length) throw Error("unterminated object");
                char c = _text[_at++];
                if (c == '}') return obj;
                if (c != ',') { _at--; throw Error("expected ',' or '}' in an object"); }
            }
        }

        JsonValue ReadArray(int depth)
        {
            var arr = JsonValue.NewArray();
            _at++; // [
            SkipSpace();
            if (_at < _text.Length && _text[_at] == ']') { _at++; return arr; }
            while (true)
            {
                SkipSpace();
                arr.Items.Add(ReadValue(depth + 1));
                SkipSpace();
                if (_at >= _text.Length) throw Error("unterminated array");
                char c = _text[_at++];
                if (c == ']') return arr;
                if (c != ',') { _at--; throw Error("expected ',' or ']' in an array"); }
            }
        }

        string ReadString()
        {
            _at++; // opening quote
            var sb = new StringBuilder();
            while (true)
            {
                if (_at >= _text.Length) throw Error("unterminated string");
                char c = _text[_at++];
                if (c == '"') return sb.ToString();
                if (c < ' ') { _at--; throw Error("control character in a string"); }
                if (c != '\\') { sb.Append(c); continue; }
                if (_at >= _text.Length) throw Error("unterminated escape");
                char e = _text[_at++];
                switch (e)
                {
                    case '"': sb.Append('"'); break;
                    case '\\': sb.Append('\\'); break;
                    case '/': sb.Append('/'); break;
                    case 'b': sb.Append('\b'); break;
                    case 'f': sb.Append('\f'); break;
                    case 'n': sb.Append('\n'); break;
                    case 'r': sb.Append('\r'); break;
                    case 't': sb.Append('\t'); break;
                    case 'u':
                        if (_at + 4 > _text.Length) throw Error("short \\u escape");
                        int code;
                        if (!int.TryParse(_text.Substring(_at, 4), NumberStyles.AllowHexSpecifier,
                                          CultureInfo.InvariantCulture, out code))
                            throw Error("bad \\u escape");
                        sb.Append((char)code);
                        _at += 4;
                        break;
                    default:
                        _at--;
                        throw Error("bad escape '\\" + e + "'");
                }
            }
        }

        JsonValue ReadNumber()
        {
            int start = _at;
            if (_text[_at] == '-') _at++;
            int digits = _at;
            while (_at < _text.Length && _text[_at] >= '0' && _text[_at] <= '9') _at++;
            if (_at == digits) throw Error("a number needs digits");
            if (_text[digits] == '0' && _at - digits > 1) { _at = digits; throw Error("leading zero in a number"); }
            if (_at < _text.Length && _text[_at] == '.')
            {
                _at++;
                int frac = _at;
                while (_at < _text.Length && _text[_at] >= '0' && _text[_at] <= '9') _at++;
                if (_at == frac) throw Error("a fraction needs digits");
            }
            if (_at < _text.Length && (_text[_at] == 'e' || _text[_at] == 'E'))
            {
                _at++;
                if (_at < _text.Length && (_text[_at] == '+' || _text[_at] == '-')) _at++;
                int exp = _at;
                while (_at < _text.Length && _text[_at] >= '0' && _text[_at] <= '9') _at++;
                if (_at == exp) throw Error("an exponent needs digits");
            }
            double v;
            string token = _text.Substring(start, _at - start);
            if (!double.TryParse(token, NumberStyles.Float, CultureInfo.InvariantCulture, out v)
                || double.IsInfinity(v = ExactDouble.Correct(token, v)))
            {
                _at = start;
                throw Error("number out of range");
            }
            // .NET Framework and Mono parse "-0.0" as +0; the stream's floats keep their sign.
            if (v == 0.0 && _text[start] == '-') v = -0.0;
            return JsonValue.FromNumber(v);
        }
    }

    /// Decimal text to the nearest double (ties to even), as IEEE 754 and Python require.
    /// Mono's double.Parse can be one unit in the last place off: it reads "1797351112.178599"
    /// as 1797351112.1785989, the double below. Numbers under 2^53 in their digits with small
    /// exponents (nearly all the stream sends) take one exact division; the rest are checked
    /// against the midpoints to their neighbours with exact integer arithmetic.
    static class ExactDouble
    {
        const int MaxDigits = 800, MaxExponent = 800;  // far past any double; beyond, trust Parse

        static readonly double[] Pow10 = {
            1e0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9, 1e10, 1e11,
            1e12, 1e13, 1e14, 1e15, 1e16, 1e17, 1e18, 1e19, 1e20, 1e21, 1e22 };

        /// The double nearest to the JSON number `token`, starting from Parse's `guess`.
        public static double Correct(string token, double guess)
        {
            if (double.IsNaN(guess)) return guess;
            bool negative = token[0] == '-';
            var digits = new StringBuilder();
            int exponent = 0, i = negative ? 1 : 0;
            for (; i < token.Length && char.IsDigit(token[i]); i++) digits.Append(token[i]);
            if (i < token.Length && token[i] == '.')
                for (i++; i < token.Length && char.IsDigit(token[i]); i++) { digits.Append(token[i]); exponent--; }
            if (i < token.Length)  // e or E
            {
                int e;
                if (!int.TryParse(token.Substring(i + 1), NumberStyles.AllowLeadingSign,
                                  CultureInfo.InvariantCulture, out e) || Math.Abs(e) > MaxExponent) return guess;
                exponent += e;
            }
            string m = digits.ToString().TrimStart('0');
            int trailing = m.Length - m.TrimEnd('0').Length;
            m = m.Substring(0, m.Length - trailing);
            exponent += trailing;
            if (m.Length == 0) return guess;  // zero, with its sign
            if (m.Length > MaxDigits || Math.Abs(exponent) > MaxExponent) return guess;
            // Parse may round a number near the ends of the range to 0 or infinity; walk from there.
            double start = double.IsInfinity(guess) ? double.MaxValue : guess == 0.0 ? double.Epsilon : Math.Abs(guess);
            double magnitude;
            ulong small;
            if (m.Length <= 19 && ulong.TryParse(m, NumberStyles.None, CultureInfo.InvariantCulture, out small)
                && small < (1UL << 53) && Math.Abs(exponent) <= 22)
            {
                // Both operands are exact doubles, so one IEEE operation rounds correctly.
                magnitude = exponent >= 0 ? small * Pow10[exponent] : small / Pow10[-exponent];
            }
            else magnitude = Nearest(Natural.FromDigits(m), exponent, start);
            return negative ? -magnitude : magnitude;
        }

        // Walks from `d` to the double nearest M * 10^E.
        static double Nearest(Natural mantissa, int exponent, double d)
        {
            for (int step = 0; step < 64 && !double.IsInfinity(d); step++)
            {
                int above = CompareToUpperMidpoint(mantissa, exponent, d);
                if (above > 0 || (above == 0 && IsOdd(d))) { d = Next(d); continue; }
                if (d == 0.0) return d;
                double below = Previous(d);
                int under = CompareToUpperMidpoint(mantissa, exponent, below);
                if (under < 0 || (under == 0 && IsOdd(d))) { d = below; continue; }
                return d;
            }
            return d;
        }

        static bool IsOdd(double d) { return (BitConverter.DoubleToInt64Bits(d) & 1) != 0; }
        static double Next(double d) { return BitConverter.Int64BitsToDouble(BitConverter.DoubleToInt64Bits(d) + 1); }
        static double Previous(double d) { return BitConverter.Int64BitsToDouble(BitConverter.DoubleToInt64Bits(d) - 1); }

        // Sign of M * 10^E - (d + ulp(d)/2) for d >= 0, in integers: (2m + 1) * 2^(k - 1) is the midpoint.
        static int CompareToUpperMidpoint(Natural mantissa, int exponent, double d)
        {
            long bits = BitConverter.DoubleToInt64Bits(d);
            int biased = (int)((bits >> 52) & 0x7FF);
            long fraction = bits & ((1L << 52) - 1);
            long m = biased == 0 ? fraction : fraction | (1L << 52);
            int k = (biased == 0 ? 1 : biased) - 1075;
            Natural left = mantissa.Times10(Math.Max(exponent, 0)).Times2(Math.Max(1 - k, 0));
            Natural right = Natural.From((ulong)(2 * m + 1)).Times10(Math.Max(-exponent, 0)).Times2(Math.Max(k - 1, 0));
            return Natural.Compare(left, right);
        }
    }

    /// A non-negative integer of any size (little-endian 32-bit limbs), with just what ExactDouble needs.
    sealed class Natural
    {
        readonly List<uint> _limbs;

        Natural(List<uint> limbs) { _limbs = limbs; Trim(); }

        public static Natural From(ulong v) { return new Natural(new List<uint> { (uint)v, (uint)(v >> 32) }); }

        public static Natural FromDigits(string digits)
        {
            var n = new Natural(new List<uint> { 0 });
            foreach (char c in digits) n = n.MultiplyAdd(10, (uint)(c - '0'));
            return n;
        }

        public Natural Times10(int power)
        {
            var n = this;
            for (; power >= 9; power -= 9) n = n.MultiplyAdd(1000000000u, 0);
            return power > 0 ? n.MultiplyAdd((uint)Math.Pow(10, power), 0) : n;
        }

        public Natural Times2(int power)
        {
            var limbs = new List<uint>(new uint[power / 32]);
            int shift = power % 32;
            uint carry = 0;
            foreach (uint limb in _limbs)
            {
                limbs.Add(shift == 0 ? limb : (limb << shift) | carry);
                carry = shift == 0 ? 0 : limb >> (32 - shift);
            }
            limbs.Add(carry);
            return new Natural(limbs);
        }

        Natural MultiplyAdd(uint factor, uint add)
        {
            var limbs = new List<uint>(_limbs.Count + 1);
            ulong carry = add;
            foreach (uint limb in _limbs)
            {
                ulong p = (ulong)limb * factor + carry;
                limbs.Add((uint)p);
                carry = p >> 32;
            }
            limbs.Add((uint)carry);
            return new Natural(limbs);
        }

        void Trim()
        {
            while (_limbs.Count > 1 && _limbs[_limbs.Count - 1] == 0) _limbs.RemoveAt(_limbs.Count - 1);
        }

        public static int Compare(Natural a, Natural b)
        {
            if (a._limbs.Count != b._limbs.Count) return a._limbs.Count.CompareTo(b._limbs.Count);
            for (int i = a._limbs.Count - 1; i >= 0; i--)
                if (a._limbs[i] != b._limbs[i]) return a._limbs[i].CompareTo(b._limbs[i]);
            return 0;
        }
    }
}
