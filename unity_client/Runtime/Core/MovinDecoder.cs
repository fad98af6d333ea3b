// Decodes the stream's binary (MOVP) and JSON messages; docs/protocol.md documents every byte.
using System;
using System.Collections.Generic;
using System.Text;

namespace Movin.Client.Core
{
    public static class MovinDecoder
    {
        public const int ProtocolVersion = 1;
        /// Version 2 (?v=2): every person's poses, enter and leave events.
        public const int PeopleVersion = 2;
        public const int HeaderSize = 12;
        public const int PoseFixedSize = 16;
        public const int MaxJoints = 1024;
        public const byte TypeSkeleton = 1;
        public const byte TypePose = 2;
        public const byte TypePoseStamped = 3;
        public const int StampSize = 45;
        public const byte TypeEnter = 4;
        public const byte TypeLeave = 5;
        public const int PersonPrefixSize = 5;
        public const int EventSize = 16;
        static readonly string[] PersonStates = { "tracking", "coasting" };

        static readonly UTF8Encoding StrictUtf8 = new UTF8Encoding(false, true);

        /// Decodes one whole binary WebSocket message.
        public static MovinMessage DecodeBinary(byte[] data) { return DecodeBinary(data, 0, data.Length); }

        /// Decodes exactly one message occupying data[offset .. offset + count).
        public static MovinMessage DecodeBinary(byte[] data, int offset, int count)
        {
            int used;
            var message = DecodeBinaryAt(data, offset, offset + count, out used);
            if (used != offset + count)
                throw new MovinProtocolException((offset + count - used) + " trailing bytes after a message");
            return message;
        }

        /// Decodes messages laid back to back (the sample file's layout).
        public static List<MovinMessage> DecodeBinaryStream(byte[] data)
        {
            var messages = new List<MovinMessage>();
            int at = 0;
            while (at < data.Length)
            {
                int next;
                messages.Add(DecodeBinaryAt(data, at, data.Length, out next));
                at = next;
            }
            return messages;
        }

        /// Decodes the message starting at data[at]; next is where the following one starts.
        /// Unknown message types are returned as Kind Unknown (skippable, see the versioning rules).
        public static MovinMessage DecodeBinaryAt(byte[] data, int at, int end, out int next)
        {
            int available = end - at;
            if (available >= 4 && !(data[at] == 'M' && data[at + 1] == 'O' && data[at + 2] == 'V' && data[at + 3] == 'P'))
                throw new MovinProtocolException("bad magic " + Hex(data, at, 4) + " at byte " + at + " (expected MOVP)");
            if (available < HeaderSize)
                throw new MovinProtocolException("truncated header: " + available + " bytes, a MOVP header needs " + HeaderSize);
            int version = U16(data, at + 4);
            byte type = data[at + 6];
            byte flags = data[at + 7];
            uint length = U32(data, at + 8);
            if (version != ProtocolVersion && version != PeopleVersion)
                throw new MovinProtocolException("unsupported version " + version + " (this decoder speaks " + ProtocolVersion + ", " + PeopleVersion + ")");
            if (flags != 0)
                throw new MovinProtocolException("nonzero flags 0x" + flags.ToString("x2") + " (version " + version + " defines none)");
            int start = at + HeaderSize;
            if ((long)length > end - start)
                throw new MovinProtocolException("payload length says " + length + " bytes but " + (end - start) + " remain");
            next = start + (int)length;
            if (type == TypeSkeleton)
            {
                string text;
                try { text = StrictUtf8.GetString(data, start, (int)length); }
                catch (ArgumentException e) { throw new MovinProtocolException("skeleton payload is not UTF-8: " + e.Message); }
                return DecodeJson(text);
            }
            if (type == TypePose && version == PeopleVersion)
            {
                if (length < PersonPrefixSize)
                    throw new MovinProtocolException("version 2 pose payload of " + length + " bytes is shorter than its " + PersonPrefixSize + "-byte person prefix");
                byte state = data[start + 4];
                if (state >= PersonStates.Length)
                    throw new MovinProtocolException("unknown person state " + state);
                var personPose = DecodePosePayload(data, start + PersonPrefixSize, (int)length - PersonPrefixSize);
                personPose.Person = U32(data, start);
                personPose.PersonState = PersonStates[state];
                return new MovinMessage { Kind = MovinMessageKind.Pose, Pose = personPose };
            }
            if (type == TypeEnter || type == TypeLeave)
            {
                if (version != PeopleVersion)
                    throw new MovinProtocolException("message type " + type + " needs version 2, got " + version);
                return DecodeEvent(data, start, (int)length, type);
            }
            if (type == TypePoseStamped && version == PeopleVersion)
                throw new MovinProtocolException("version 2 has no stamped poses (type 3)");
            if (type == TypePose)
                return new MovinMessage { Kind = MovinMessageKind.Pose, Pose = DecodePosePayload(data, start, (int)length) };
            if (type == TypePoseStamped)
            {
                if (length < StampSize)
                    throw new MovinProtocolException("stamped pose payload of " + length + " bytes is shorter than its " + StampSize + "-byte stamp");
                byte stampFlags = data[start + 4];
                if ((stampFlags & ~3) != 0)
                    throw new MovinProtocolException("unknown stamp flags 0x" + stampFlags.ToString("x2"));
                var stamped = DecodePosePayload(data, start + StampSize, (int)length - StampSize);
                stamped.Stamp = new MovinStamp
                {
                    HasStamp = true, Rate = F32(data, start), Predicted = (stampFlags & 1) != 0,
                    Corrected = (stampFlags & 2) != 0, SourceSeq = U32(data, start + 5),
                    SourceTimestamp = F64(data, start + 9), HorizonMs = F32(data, start + 17),
                    ServerReceived = F64(data, start + 21), ServerPose = F64(data, start + 29),
                    ServerOut = F64(data, start + 37),
                };
                return new MovinMessage { Kind = MovinMessageKind.Pose, Pose = stamped };
            }
            return new MovinMessage { Kind = MovinMessageKind.Unknown, Text = "binary type " + type };
        }

        static MovinMessage DecodeEvent(byte[] data, int start, int length, byte type)
        {
            string kind = type == TypeEnter ? "enter" : "leave";
            if (length < EventSize)
                throw new MovinProtocolException(kind + " payload of " + length + " bytes is shorter than " + EventSize);
            var e = new MovinPersonEvent { Seq = U32(data, start), Timestamp = F64(data, start + 4), Person = U32(data, start + 12) };
            int at = start + EventSize, end = start + length;
            if (type == TypeEnter)
            {
                if (at + 2 > end) throw new MovinProtocolException("enter payload of " + length + " bytes has no joint count");
                int joints = U16(data, at);
                if (joints < 1 || joints > MaxJoints)
                    throw new MovinProtocolException("enter joint count " + joints + " outside 1.." + MaxJoints);
                at += 2;
                if (end - at != 12 * joints)
                    throw new MovinProtocolException("enter with " + joints + " joints needs " + (at - start + 12 * joints) + " payload bytes, got " + length);
                e.Offsets = new Vec3[joints];
                for (int j = 0; j < joints; j++, at += 12)
                    e.Offsets[j] = new Vec3(F32(data, at), F32(data, at + 4), F32(data, at + 8));
            }
            if (at != end)
                throw new MovinProtocolException((end - at) + " unexpected bytes at the end of a " + kind + " payload");
            return new MovinMessage { Kind = type == TypeEnter ? MovinMessageKind.Enter : MovinMessageKind.Leave, Event = e };
        }

        static MovinPose DecodePosePayload(byte[] data, int start, int length)
        {
            if (length < PoseFixedSize)
                throw new MovinProtocolException("pose payload of " + length + " bytes is shorter than its " + PoseFixedSize + "-byte header");
            uint seq = U32(data, start);
            double timestamp = F64(data, start + 4);
            int joints = U16(data, start + 12);
            int stages = U16(data, start + 14);
            if (joints < 1 || joints > MaxJoints)
                throw new MovinProtocolException("pose joint count " + joints + " outside 1.." + MaxJoints);
            int at = start + PoseFixedSize;
            int end = start + length;
            int fixedEnd = at + 4 * (3 + 7 * joints + 2);
            if (fixedEnd > end)
                throw new MovinProtocolException("pose with " + joints + " joints needs " + (fixedEnd - start) + " payload bytes, got " + length);
            var pose = MovinPose.Allocate(joints);
            pose.Seq = seq;
            pose.Timestamp = timestamp;
            pose.RootPosition = new Vec3(F32(data, at), F32(data, at + 4), F32(data, at + 8));
            at += 12;
            for (int j = 0; j < joints; j++, at += 16)
                pose.Rotations[j] = new Quat(F32(data, at), F32(data, at + 4), F32(data, at + 8), F32(data, at + 12));
            for (int j = 0; j < joints; j++, at += 12)
                pose.Offsets[j] = new Vec3(F32(data, at), F32(data, at + 4), F32(data, at + 8));
            pose.ContactLeft = F32(data, at);
            pose.ContactRight = F32(data, at + 4);
            at += 8;
            pose.LatencyStages = new string[stages];
            pose.LatencyMs = new float[stages];
            for (int i = 0; i < stages; i++)
            {
                if (at >= end)
                    throw new MovinProtocolException("pose payload ends before latency entry " + i + " of " + stages);
                int size = data[at];
                if (at + 1 + size + 4 > end)
                    throw new MovinProtocolException("latency entry " + i + " of " + stages + " runs past the payload end");
                try { pose.LatencyStages[i] = StrictUtf8.GetString(data, at + 1, size); }
                catch (ArgumentException e) { throw new MovinProtocolException("latency entry " + i + " name is not UTF-8: " + e.Message); }
                pose.LatencyMs[i] = F32(data, at + 1 + size);
                at += 1 + size + 4;
            }
            if (at != end)
                throw new MovinProtocolException((end - at) + " unexpected bytes at the end of a pose payload");
            return pose;
        }

        /// Decodes one JSON text message.
        public static MovinMessage DecodeJson(string text)
        {
            JsonValue root;
            try { root = MovinJson.Parse(text); }
            catch (JsonParseException e) { throw new MovinProtocolException(e.Message); }
            return DecodeJson(root);
        }

        /// Decodes one parsed JSON message.
        public static MovinMessage DecodeJson(JsonValue root)
        {
            if (root.Kind != JsonKind.Object)
                throw new MovinProtocolException("a stream message must be an object, got " + root);
            var type = root.Get("type");
            if (type == null || type.Kind != JsonKind.String)
                throw new MovinProtocolException("a stream message needs a string 'type'");
            switch (type.String)
            {
                case "skeleton": return new MovinMessage { Kind = MovinMessageKind.Skeleton, Skeleton = ReadSkeleton(root) };
                case "pose": return new MovinMessage { Kind = MovinMessageKind.Pose, Pose = ReadPose(root) };
                case "enter":
                case "leave":
                    return new MovinMessage
                    {
                        Kind = type.String == "enter" ? MovinMessageKind.Enter : MovinMessageKind.Leave,
                        Event = ReadEvent(root, type.String == "enter"),
                    };
                case "error":
                    var msg = root.Get("message");
                    return new MovinMessage { Kind = MovinMessageKind.Error, Text = msg != null && msg.Kind == JsonKind.String ? msg.String : "(no message)" };
                default:
                    return new MovinMessage { Kind = MovinMessageKind.Unknown, Text = type.String };
            }
        }

        static MovinSkeleton ReadSkeleton(JsonValue o)
        {
            var s = new MovinSkeleton();
            s.Protocol = (int)Num(o, "protocol");
            if (s.Protocol != ProtocolVersion && s.Protocol != PeopleVersion)
                throw new MovinProtocolException("unsupported protocol " + s.Protocol + " (this decoder speaks " + ProtocolVersion + ", " + PeopleVersion + ")");
            var names = Arr(o, "joint_names", -1);
            int joints = names.Count;
            if (joints < 1 || joints > MaxJoints)
                throw new MovinProtocolException("skeleton joint count " + joints + " outside 1.." + MaxJoints);
            s.JointNames = new string[joints];
            for (int j = 0; j < joints; j++)
            {
                if (names[j].Kind != JsonKind.String) throw new MovinProtocolException("joint_names[" + j + "] is not a string");
                s.JointNames[j] = names[j].String;
            }
            var parents = Arr(o, "parents", joints);
            s.Parents = new int[joints];
            for (int j = 0; j < joints; j++)
            {
                s.Parents[j] = (int)Elem(parents, j, "parents");
                bool ok = j == 0 ? s.Parents[j] == -1 : s.Parents[j] >= 0 && s.Parents[j] < j;
                if (!ok) throw new MovinProtocolException("parents[" + j + "] = " + s.Parents[j] + ": need -1 for joint 0 and parents[j] < j");
            }
            s.Offsets = Vec3s(Arr(o, "offsets", joints), "offsets");
            s.TPoseRotations = Quats(Arr(o, "tpose_rotations", joints), "tpose_rotations");
            s.Fps = Num(o, "fps");
            var axes = o.Get("axes");
            s.Up = Str(axes, "up", "+y");
            s.Forward = Str(axes, "forward", "+z");
            s.Handedness = Str(axes, "handedness", "right");
            s.QuaternionOrder = Str(o, "quaternion_order", "xyzw");
            s.Units = Str(o, "units", "m");
            if (s.Up != "+y" || s.Handedness != "right" || s.QuaternionOrder != "xyzw" || s.Units != "m")
                throw new MovinProtocolException("unsupported conventions: up " + s.Up + ", handedness " + s.Handedness
                    + ", quaternion order " + s.QuaternionOrder + ", units " + s.Units + " (expected +y, right, xyzw, m)");
            return s;
        }

        static MovinPose ReadPose(JsonValue o)
        {
            var rotations = Arr(o, "rotations", -1);
            int joints = rotations.Count;
            if (joints < 1 || joints > MaxJoints)
                throw new MovinProtocolException("pose joint count " + joints + " outside 1.." + MaxJoints);
            var pose = MovinPose.Allocate(joints);
            double seq = Num(o, "seq");
            if (seq < 0 || seq > uint.MaxValue || seq != Math.Floor(seq))
                throw new MovinProtocolException("seq must be an integer in 0..2^32-1, got " + seq);
            pose.Seq = (uint)seq;
            pose.Timestamp = Num(o, "timestamp");
            var root = Vec3s(Wrap(Arr(o, "root_position", 3)), "root_position");
            pose.RootPosition = root[0];
            pose.Rotations = Quats(rotations, "rotations");
            pose.Offsets = Vec3s(Arr(o, "offsets", joints), "offsets");
            var contacts = Arr(o, "contacts", 2);
            pose.ContactLeft = (float)Elem(contacts, 0, "contacts");
            pose.ContactRight = (float)Elem(contacts, 1, "contacts");
            var latency = o.Get("latency_ms");
            if (latency == null || latency.Kind != JsonKind.Object)
                throw new MovinProtocolException("pose needs an object 'latency_ms'");
            pose.LatencyStages = new string[latency.Count];
            pose.LatencyMs = new float[latency.Count];
            for (int i = 0; i < latency.Count; i++)
            {
                var m = latency.Members[i];
                if (m.Value.Kind != JsonKind.Number) throw new MovinProtocolException("latency_ms[\"" + m.Key + "\"] is not a number");
                pose.LatencyStages[i] = m.Key;
                pose.LatencyMs[i] = (float)m.Value.Number;
            }
            if (o.Get("rate") != null) pose.Stamp = ReadStamp(o);
            if (o.Get("person") != null)
            {
                pose.Person = PersonId(o);
                pose.PersonState = Str(o, "state", null);
                if (Array.IndexOf(PersonStates, pose.PersonState) < 0)
                    throw new MovinProtocolException("unknown person state " + (pose.PersonState ?? "(none)"));
            }
            return pose;
        }

        static uint PersonId(JsonValue o)
        {
            double person = Num(o, "person");
            if (person < 1 || person > uint.MaxValue || person != Math.Floor(person))
                throw new MovinProtocolException("person must be an integer in 1..2^32-1, got " + person);
            return (uint)person;
        }

        static MovinPersonEvent ReadEvent(JsonValue o, bool enter)
        {
            double seq = Num(o, "seq");
            if (seq < 0 || seq > uint.MaxValue || seq != Math.Floor(seq))
                throw new MovinProtocolException("seq must be an integer in 0..2^32-1, got " + seq);
            var e = new MovinPersonEvent { Seq = (uint)seq, Timestamp = Num(o, "timestamp"), Person = PersonId(o) };
            if (enter)
            {
                var offsets = Arr(o, "offsets", -1);
                if (offsets.Count < 1 || offsets.Count > MaxJoints)
                    throw new MovinProtocolException("enter joint count " + offsets.Count + " outside 1.." + MaxJoints);
                e.Offsets = Vec3s(offsets, "offsets");
            }
            return e;
        }

        static MovinStamp ReadStamp(JsonValue o)
        {
            var times = o.Get("server_time");
            if (times == null || times.Kind != JsonKind.Object)
                throw new MovinProtocolException("a stamped pose needs an object 'server_time'");
            double sourceSeq = Num(o, "source_seq");
            if (sourceSeq < 0 || sourceSeq > uint.MaxValue || sourceSeq != Math.Floor(sourceSeq))
                throw new MovinProtocolException("source_seq must be an integer in 0..2^32-1, got " + sourceSeq);
            return new MovinStamp
            {
                HasStamp = true, Rate = Num(o, "rate"), Predicted = Bool(o, "predicted"), Corrected = Bool(o, "corrected"),
                SourceSeq = (uint)sourceSeq, SourceTimestamp = Num(o, "source_timestamp"),
                HorizonMs = (float)Num(o, "horizon_ms"), ServerReceived = Num(times, "received"),
                ServerPose = Num(times, "pose"), ServerOut = Num(times, "out"),
            };
        }

        static bool Bool(JsonValue o, string key)
        {
            var v = o.Get(key);
            if (v == null || v.Kind != JsonKind.Bool) throw new MovinProtocolException("'" + key + "' must be true or false");
            return v.Bool;
        }

        static JsonValue Wrap(JsonValue v) { var a = JsonValue.NewArray(); a.Items.Add(v); return a; }

        static double Num(JsonValue o, string key)
        {
            var v = o.Get(key);
            if (v == null) throw new MovinProtocolException("missing key '" + key + "'");
            if (v.Kind != JsonKind.Number) throw new MovinProtocolException("'" + key + "' must be a number, got " + v);
            return v.Number;
        }

        static string Str(JsonValue o, string key, string fallback)
        {
            var v = o == null ? null : o.Get(key);
            if (v == null) return fallback;
            if (v.Kind != JsonKind.String) throw new MovinProtocolException("'" + key + "' must be a string, got " + v);
            return v.String;
        }

        static JsonValue Arr(JsonValue o, string key, int expected)
        {
            var v = o.Get(key);
            if (v == null) throw new MovinProtocolException("missing key '" + key + "'");
            if (v.Kind != JsonKind.Array) throw new MovinProtocolException("'" + key + "' must be an array, got " + v);
            if (expected >= 0 && v.Count != expected)
                throw new MovinProtocolException("'" + key + "' has " + v.Count + " entries, expected " + expected);
            return v;
        }

        static double Elem(JsonValue arr, int i, string name)
        {
            var v = arr[i];
            if (v.Kind != JsonKind.Number) throw new MovinProtocolException(name + "[" + i + "] must be a number, got " + v);
            return v.Number;
        }

        static float[] Floats(JsonValue row, int n, string name)
        {
            if (row.Kind != JsonKind.Array || row.Count != n)
                throw new MovinProtocolException(name + " must be an array of " + n + " numbers, got " + row);
            var f = new float[n];
            for (int k = 0; k < n; k++) f[k] = (float)Elem(row, k, name);
            return f;
        }

        static Vec3[] Vec3s(JsonValue arr, string name)
        {
            var result = new Vec3[arr.Count];
            for (int j = 0; j < arr.Count; j++)
            {
                var f = Floats(arr[j], 3, name + "[" + j + "]");
                result[j] = new Vec3(f[0], f[1], f[2]);
            }
            return result;
        }

        static Quat[] Quats(JsonValue arr, string name)
        {
            var result = new Quat[arr.Count];
            for (int j = 0; j < arr.Count; j++)
            {
                var f = Floats(arr[j], 4, name + "[" + j + "]");
                result[j] = new Quat(f[0], f[1], f[2], f[3]);
            }
            return result;
        }

        // Little-endian readers that do not depend on the machine's byte order.
        static int U16(byte[] d, int i) { return d[i] | (d[i + 1] << 8); }
        static uint U32(byte[] d, int i) { return (uint)(d[i] | (d[i + 1] << 8) | (d[i + 2] << 16) | (d[i + 3] << 24)); }

        static float F32(byte[] d, int i)
        {
            if (BitConverter.IsLittleEndian) return BitConverter.ToSingle(d, i);
            var tmp = new byte[] { d[i + 3], d[i + 2], d[i + 1], d[i] };
            return BitConverter.ToSingle(tmp, 0);
        }

        static double F64(byte[] d, int i)
        {
            long bits = (long)U32(d, i) | ((long)U32(d, i + 4) << 32);
            return BitConverter.Int64BitsToDouble(bits);
        }

        static string Hex(byte[] d, int at, int n)
        {
            var sb = new StringBuilder();
            for (int i = 0; i < n; i++) sb.Append(d[at + i].ToString("x2"));
            return sb.ToString();
        }
    }
}
