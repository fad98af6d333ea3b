// The committed sample (tests/fixtures/pose_sample.*) decodes to exactly the values Python encoded.
using System;
using System.Collections.Generic;
using System.IO;
using Movin.Client.Core;

namespace Movin.Client.Tests
{
    public static class ProtocolTests
    {
        static byte[] SampleBytes() { return File.ReadAllBytes(Path.Combine(TestRunner.FixturesDir, "pose_sample.bin")); }
        static JsonValue SampleJson() { return MovinJson.Parse(File.ReadAllText(Path.Combine(TestRunner.FixturesDir, "pose_sample.json"))); }

        static float F(JsonValue v) { return (float)v.Number; }

        static void ExpectSkeleton(JsonValue e, MovinSkeleton s, string what)
        {
            Check.Equal("skeleton", e.Get("type").String, what + " type");
            Check.Equal((int)e.Get("protocol").Number, s.Protocol, what + " protocol");
            var names = e.Get("joint_names");
            Check.Equal(names.Count, s.JointCount, what + " joint count");
            for (int j = 0; j < names.Count; j++)
            {
                Check.Equal(names[j].String, s.JointNames[j], what + " name " + j);
                Check.Equal((int)e.Get("parents")[j].Number, s.Parents[j], what + " parent " + j);
                for (int k = 0; k < 3; k++)
                    Check.Exact(F(e.Get("offsets")[j][k]), Comp(s.Offsets[j], k), what + " offset " + j + "." + k);
                for (int k = 0; k < 4; k++)
                    Check.Exact(F(e.Get("tpose_rotations")[j][k]), Comp(s.TPoseRotations[j], k), what + " tpose " + j + "." + k);
            }
            Check.Equal(e.Get("fps").Number, s.Fps, what + " fps");
            Check.Equal("+y", s.Up, what + " up");
            Check.Equal("+z", s.Forward, what + " forward");
            Check.Equal("right", s.Handedness, what + " handedness");
        }

        static void ExpectPose(JsonValue e, MovinPose p, string what)
        {
            Check.Equal("pose", e.Get("type").String, what + " type");
            Check.Equal((uint)e.Get("seq").Number, p.Seq, what + " seq");
            Check.Equal(e.Get("timestamp").Number, p.Timestamp, what + " timestamp");
            for (int k = 0; k < 3; k++) Check.Exact(F(e.Get("root_position")[k]), Comp(p.RootPosition, k), what + " root " + k);
            var rotations = e.Get("rotations");
            Check.Equal(rotations.Count, p.JointCount, what + " joints");
            for (int j = 0; j < rotations.Count; j++)
            {
                for (int k = 0; k < 4; k++) Check.Exact(F(rotations[j][k]), Comp(p.Rotations[j], k), what + " rotation " + j + "." + k);
                for (int k = 0; k < 3; k++) Check.Exact(F(e.Get("offsets")[j][k]), Comp(p.Offsets[j], k), what + " offset " + j + "." + k);
            }
            Check.Exact(F(e.Get("contacts")[0]), p.ContactLeft, what + " contact left");
            Check.Exact(F(e.Get("contacts")[1]), p.ContactRight, what + " contact right");
            var latency = e.Get("latency_ms");
            Check.Equal(latency.Count, p.LatencyStages.Length, what + " latency count");
            for (int i = 0; i < latency.Count; i++)
            {
                Check.Equal(latency.Members[i].Key, p.LatencyStages[i], what + " latency name " + i);
                Check.Exact(F(latency.Members[i].Value), p.LatencyMs[i], what + " latency " + i);
            }
        }

        public static float Comp(Vec3 v, int k) { return k == 0 ? v.x : k == 1 ? v.y : v.z; }
        public static float Comp(Quat q, int k) { return k == 0 ? q.x : k == 1 ? q.y : k == 2 ? q.z : q.w; }

        [MovinTest]
        public static void BinarySampleDecodesToTheJsonValues()
        {
            var messages = MovinDecoder.DecodeBinaryStream(SampleBytes());
            var expected = SampleJson();
            Check.Equal(expected.Count, messages.Count, "message count");
            Check.Equal(5, messages.Count, "sample holds a skeleton and four poses");
            Check.Equal(MovinMessageKind.Skeleton, messages[0].Kind, "first message kind");
            ExpectSkeleton(expected[0], messages[0].Skeleton, "binary skeleton");
            for (int i = 1; i < messages.Count; i++)
            {
                Check.Equal(MovinMessageKind.Pose, messages[i].Kind, "message " + i + " kind");
                ExpectPose(expected[i], messages[i].Pose, "binary pose " + i);
            }
        }

        [MovinTest]
        public static void BinarySampleHasTheKnownEdgeCases()
        {
            var m = MovinDecoder.DecodeBinaryStream(SampleBytes());
            var s = m[0].Skeleton;
            Check.Equal(22, s.JointCount, "Bandai joints");
            Check.Equal("joint_Root", s.JointNames[0], "root name");
            Check.Equal("Toes_R", s.JointNames[21], "last name");
            Check.Equal(20, s.Parents[21], "Toes_R parent");
            Check.Exact(0.939241f, s.Offsets[1].y, "Hips rest height");
            Check.Equal(0u, m[1].Pose.Seq, "first seq");
            Check.Equal(uint.MaxValue, m[4].Pose.Seq, "last seq is 2^32-1");
            Check.Equal(1700000000.05, m[1].Pose.Timestamp, "first timestamp");
            Check.Exact(0.1f, m[1].Pose.RootPosition.x, "root x");
            Check.Exact(6.67f, m[1].Pose.TotalLatencyMs, "total latency");
            Check.Equal(0, m[2].Pose.LatencyStages.Length, "empty latency");
            Check.Equal("mod\u00e8le", m[3].Pose.LatencyStages[0], "UTF-8 stage name");
            Check.Exact(3.25f, m[3].Pose.Latency("mod\u00e8le"), "UTF-8 stage value");
            Check.Exact(-0.0f, m[3].Pose.RootPosition.x, "negative zero survives");
            Check.Exact(1e-8f, m[3].Pose.RootPosition.y, "tiny value");
            Check.Exact(12345.678f, m[3].Pose.RootPosition.z, "large value");
        }

        [MovinTest]
        public static void TimestampsPrintAsTheSameDouble()
        {
            // A stream timestamp that Mono's "R" format shortens to a different double.
            double t = MovinDecoder.DecodeJson("{\"type\": \"pose\", \"seq\": 86, \"timestamp\": 1797202585.8101301, "
                + "\"root_position\": [0, 0, 0], \"rotations\": [[0, 0, 0, 1]], \"offsets\": [[0, 0, 0]], "
                + "\"contacts\": [0, 0], \"latency_ms\": {}}").Pose.Timestamp;
            Check.Equal(4745324821988235564L, BitConverter.DoubleToInt64Bits(t), "decoded timestamp bits");
            Check.Equal("1797202585.8101301", MovinJson.FormatDouble(t), "formatted timestamp");
        }

        [MovinTest]
        public static void JsonNumbersParseToTheNearestDouble()
        {
            // Python's shortest reprs (what the server sends) and their bits, from struct.pack("<d").
            // Mono's double.Parse reads the first one a unit in the last place low.
            var cases = new Dictionary<string, long> {
                {"1797351112.178599", 4745325444952976939L},
                {"1807066095.123594", 4745366192544803063L},
                {"1801876587.3963342", 4745344426171784586L},
                {"1816879146.3697948", 4745407351464897208L},
                {"1799524200.7786255", 4745334559547184384L},
                {"1813427572.3077998", 4745392874514002686L},
                {"1808321779.6859767", 4745371459267585803L},
                {"1799091079.9218404", 4745332742906642287L},
                {"1812574184.1742818", 4745389295144740719L},
                {"1798475981.9318588", 4745330162998682515L},
                {"1810360482.6884706", 4745380010207743975L},
                {"1799446774.8858378", 4745334234799452561L},
                {"0.1", 4591870180066957722L},
                {"2.2250738585072014e-308", 4503599627370496L},
                {"5e-324", 1L},
                {"1.7976931348623157e+308", 9218868437227405311L},
                {"9007199254740993", 4845873199050653696L},  // a tie: to the even neighbour
                {"123456789012345678901234567890", 5042042089369253694L},
                {"-0.30000000000000004", -4624296097384025292L},
                {"1e23", 4950912855330343670L},
                {"4.35e-7", 4511816545050689183L},
            };
            foreach (var c in cases)
            {
                double v = MovinJson.Parse(c.Key).Number;
                Check.Equal(c.Value, BitConverter.DoubleToInt64Bits(v), "bits of " + c.Key);
            }
            // and every double printed with G17 reads back as itself
            var random = new Random(11);
            var bytes = new byte[8];
            for (int i = 0; i < 20000; i++)
            {
                random.NextBytes(bytes);
                double d = BitConverter.ToDouble(bytes, 0);
                if (double.IsNaN(d) || double.IsInfinity(d)) continue;
                string text = MovinJson.FormatDouble(d);
                Check.Equal(BitConverter.DoubleToInt64Bits(d), BitConverter.DoubleToInt64Bits(MovinJson.Parse(text).Number),
                            "round trip of " + text);
            }
            Check.Throws<JsonParseException>(() => MovinJson.Parse("1.8e308"), "number out of range", "past the largest double");
        }

        [MovinTest]
        public static void JsonSampleDecodesToTheSameValues()
        {
            var expected = SampleJson();
            for (int i = 0; i < expected.Count; i++)
            {
                var m = MovinDecoder.DecodeJson(expected[i]);
                if (i == 0) ExpectSkeleton(expected[0], m.Skeleton, "JSON skeleton");
                else ExpectPose(expected[i], m.Pose, "JSON pose " + i);
            }
            // and the skeleton exactly as the JSON stream sends it, through the text path
            var text = File.ReadAllText(Path.Combine(TestRunner.FixturesDir, "skeleton_sample.json"));
            var skeleton = MovinDecoder.DecodeJson(text);
            Check.Equal(MovinMessageKind.Skeleton, skeleton.Kind, "skeleton_sample kind");
            ExpectSkeleton(expected[0], skeleton.Skeleton, "skeleton_sample.json");
        }

        [MovinTest]
        public static void SingleMessagesDecodeAndReportTheirEnd()
        {
            var bytes = SampleBytes();
            int next;
            var first = MovinDecoder.DecodeBinaryAt(bytes, 0, bytes.Length, out next);
            Check.Equal(MovinMessageKind.Skeleton, first.Kind, "first kind");
            var second = MovinDecoder.DecodeBinaryAt(bytes, next, bytes.Length, out next);
            Check.Equal(0u, second.Pose.Seq, "second seq");
            Check.Equal(next - 714, BytesBefore(bytes, 1), "a 22-joint, 5-stage pose is 714 bytes");
            var copy = new byte[714];
            Array.Copy(bytes, BytesBefore(bytes, 1), copy, 0, 714);
            Check.Equal(0u, MovinDecoder.DecodeBinary(copy).Pose.Seq, "decode one message");
        }

        static int BytesBefore(byte[] bytes, int index)
        {
            int at = 0, next;
            for (int i = 0; i < index; i++) { MovinDecoder.DecodeBinaryAt(bytes, at, bytes.Length, out next); at = next; }
            return at;
        }

        static byte[] FirstPose()
        {
            var bytes = SampleBytes();
            int start = BytesBefore(bytes, 1);
            var copy = new byte[714];
            Array.Copy(bytes, start, copy, 0, 714);
            return copy;
        }

        [MovinTest]
        public static void BinaryErrorsNameWhatWasWrong()
        {
            var pose = FirstPose();
            var garbage = new byte[16];
            for (int i = 0; i < 16; i++) garbage[i] = (byte)'X';
            Check.Throws<MovinProtocolException>(() => MovinDecoder.DecodeBinary(garbage), "bad magic 58585858 at byte 0", "magic");
            Check.Throws<MovinProtocolException>(() => MovinDecoder.DecodeBinary(pose, 0, 7), "truncated header: 7 bytes", "truncated");
            var v2 = (byte[])pose.Clone(); v2[4] = 3;
            Check.Throws<MovinProtocolException>(() => MovinDecoder.DecodeBinary(v2), "unsupported version 3", "version");
            var flags = (byte[])pose.Clone(); flags[7] = 1;
            Check.Throws<MovinProtocolException>(() => MovinDecoder.DecodeBinary(flags), "nonzero flags 0x01", "flags");
            Check.Throws<MovinProtocolException>(() => MovinDecoder.DecodeBinary(pose, 0, 713), "payload length says 702 bytes but 701 remain", "short");
            var longer = new byte[715]; Array.Copy(pose, longer, 714);
            Check.Throws<MovinProtocolException>(() => MovinDecoder.DecodeBinary(longer), "1 trailing bytes", "trailing");
            var joints = (byte[])pose.Clone(); joints[12 + 12] = 0; joints[12 + 13] = 0;
            Check.Throws<MovinProtocolException>(() => MovinDecoder.DecodeBinary(joints), "pose joint count 0", "zero joints");
            var more = (byte[])pose.Clone(); more[12 + 12] = 23;
            Check.Throws<MovinProtocolException>(() => MovinDecoder.DecodeBinary(more), "", "joint count past the payload");
            var stages = (byte[])pose.Clone(); stages[12 + 14] = 6;
            Check.Throws<MovinProtocolException>(() => MovinDecoder.DecodeBinary(stages), "ends before latency entry 5 of 6", "stage count");
            var unknown = (byte[])pose.Clone(); unknown[6] = 9;
            Check.Equal(MovinMessageKind.Unknown, MovinDecoder.DecodeBinary(unknown).Kind, "unknown types are skippable");
        }

        [MovinTest]
        public static void JsonErrorsNameWhatWasWrong()
        {
            Check.Throws<MovinProtocolException>(() => MovinDecoder.DecodeJson("{\"type\":"), "bad JSON at char 8", "truncated");
            Check.Throws<MovinProtocolException>(() => MovinDecoder.DecodeJson("[1]"), "must be an object", "array");
            Check.Throws<MovinProtocolException>(() => MovinDecoder.DecodeJson("{\"seq\":1}"), "needs a string 'type'", "no type");
            Check.Throws<MovinProtocolException>(() => MovinDecoder.DecodeJson("{\"type\":\"pose\",\"rotations\":[[0,0,0,1]],\"seq\":1}"),
                "missing key 'timestamp'", "missing timestamp");
            Check.Throws<MovinProtocolException>(() => MovinDecoder.DecodeJson(
                "{\"type\":\"pose\",\"seq\":1,\"timestamp\":0,\"root_position\":[0,0,0],\"rotations\":[[0,0,1]],"
                + "\"offsets\":[[0,0,0]],\"contacts\":[0,0],\"latency_ms\":{}}"), "rotations[0] must be an array of 4 numbers", "short quaternion");
            Check.Throws<MovinProtocolException>(() => MovinDecoder.DecodeJson(
                "{\"type\":\"pose\",\"seq\":-1,\"timestamp\":0,\"rotations\":[[0,0,0,1]]}"), "seq must be an integer", "negative seq");
            var err = MovinDecoder.DecodeJson("{\"type\":\"error\",\"message\":\"unknown format 'xml'\"}");
            Check.Equal(MovinMessageKind.Error, err.Kind, "error kind");
            Check.Equal("unknown format 'xml'", err.Text, "error text");
            Check.Equal(MovinMessageKind.Unknown, MovinDecoder.DecodeJson("{\"type\":\"stats\"}").Kind, "unknown type");
        }

        [MovinTest]
        public static void SkeletonWithOtherConventionsIsRefused()
        {
            var text = File.ReadAllText(Path.Combine(TestRunner.FixturesDir, "skeleton_sample.json"));
            Check.Throws<MovinProtocolException>(() => MovinDecoder.DecodeJson(text.Replace("\"+y\"", "\"+z\"")),
                "unsupported conventions: up +z", "z up");
            Check.Throws<MovinProtocolException>(() => MovinDecoder.DecodeJson(text.Replace("\"protocol\":1", "\"protocol\":3")),
                "unsupported protocol 3", "protocol 3");
            Check.Throws<MovinProtocolException>(() => MovinDecoder.DecodeJson(text.Replace("\"parents\":[-1,0,", "\"parents\":[-1,1,")),
                "parents[1] = 1", "parent order");
        }
    }
}
