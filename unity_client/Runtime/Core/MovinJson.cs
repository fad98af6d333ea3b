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
            if (!double.TryParse(_text.Substring(start, _at - start), NumberStyles.Float,
                                 CultureInfo.InvariantCulture, out v) || double.IsInfinity(v))
            {
                _at = start;
                throw Error("number out of range");
            }
            // .NET Framework and Mono parse "-0.0" as +0; the stream's floats keep their sign.
            if (v == 0.0 && _text[start] == '-') v = -0.0;
            return JsonValue.FromNumber(v);
        }
    }
}
