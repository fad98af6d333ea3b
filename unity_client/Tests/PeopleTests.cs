// Version 2: the committed two-person stream (tests/fixtures/people_stream_v2.*) drives two avatars.
using System;
using System.Collections.Generic;
using System.IO;
using Movin.Client.Core;

namespace Movin.Client.Tests
{
    public static class PeopleTests
    {
        sealed class RecordingAvatar : IMovinPersonAvatar
        {
            public uint Person;
            public bool Bound;
            public Vec3[] Offsets;
            public readonly List<MovinPose> Poses = new List<MovinPose>();
            public readonly List<uint> History = new List<uint>();
            public void Bind(uint person, Vec3[] offsets) { Person = person; Offsets = offsets; Bound = true; History.Add(person); }
            public void Apply(MovinPose pose) { Check.True(Bound && pose.Person == Person, "pose of " + pose.Person + " on avatar of " + Person); Poses.Add(pose); }
            public void Release() { Bound = false; }
        }

        static byte[] SampleBytes() { return File.ReadAllBytes(Path.Combine(TestRunner.FixturesDir, "people_stream_v2.bin")); }
        static JsonValue SampleJson() { return MovinJson.Parse(File.ReadAllText(Path.Combine(TestRunner.FixturesDir, "people_stream_v2.json"))); }

        static float X(Vec3 v, int k) { return k == 0 ? v.x : k == 1 ? v.y : v.z; }

        static void Drive(List<MovinMessage> messages, JsonValue expected, string what)
        {
            var a = new RecordingAvatar();
            var b = new RecordingAvatar();
            var spare = new RecordingAvatar();
            var people = new MovinPeople(new IMovinPersonAvatar[] { a, b, spare });
            Check.Equal(expected.Count, messages.Count, what + " message count");
            var seen = new List<uint>();
            for (int i = 0; i < messages.Count; i++)
            {
                people.Handle(messages[i]);
                if (messages[i].Kind == MovinMessageKind.Enter) seen.Add(messages[i].Event.Person);
            }
            Check.Equal(2, seen.Count, what + " enter events");
            Check.Equal(2, people.Skeleton.Protocol, what + " skeleton protocol");
            Check.Equal(1u, a.History[0], what + " first avatar shows person 1");
            Check.Equal(2u, b.History[0], what + " second avatar shows person 2");
            Check.Equal(0, spare.History.Count, what + " the spare avatar stays unused");
            Check.True(!a.Bound && !b.Bound && people.People.Count == 0, what + " both left");
            // each avatar got exactly its person's poses, in order, with the values Python encoded
            var byAvatar = new Dictionary<uint, RecordingAvatar> { { 1u, a }, { 2u, b } };
            var counts = new Dictionary<uint, int> { { 1u, 0 }, { 2u, 0 } };
            for (int i = 0; i < expected.Count; i++)
            {
                var e = expected[i];
                if (e.Get("type").String == "enter")
                {
                    var avatar = byAvatar[(uint)e.Get("person").Number];
                    for (int k = 0; k < 3; k++) Check.Exact((float)e.Get("offsets")[5][k].Number, X(avatar.Offsets[5], k), what + " enter offsets");
                }
                if (e.Get("type").String != "pose") continue;
                uint person = (uint)e.Get("person").Number;
                var pose = byAvatar[person].Poses[counts[person]++];
                Check.Equal((uint)e.Get("seq").Number, pose.Seq, what + " seq");
                Check.Equal(e.Get("state").String, pose.PersonState, what + " state");
                for (int k = 0; k < 3; k++) Check.Exact((float)e.Get("root_position")[k].Number, X(pose.RootPosition, k), what + " root " + k);
                Check.Exact((float)e.Get("rotations")[7][3].Number, pose.Rotations[7].w, what + " rotation");
            }
            Check.Equal(counts[1u], a.Poses.Count, what + " person 1 poses");
            Check.Equal(counts[2u], b.Poses.Count, what + " person 2 poses");
            Check.True(a.Poses.Count >= 3 && b.Poses.Count >= 2, what + " both avatars moved");
            Check.True(a.Poses[0].RootPosition.x < -0.5f && b.Poses[0].RootPosition.x > 0.5f, what + " each avatar where its person is");
        }

        [MovinTest]
        public static void TwoPersonBinaryStreamDrivesTwoAvatars()
        {
            Drive(MovinDecoder.DecodeBinaryStream(SampleBytes()), SampleJson(), "binary");
        }

        [MovinTest]
        public static void TwoPersonJsonStreamDrivesTwoAvatars()
        {
            var json = SampleJson();
            var messages = new List<MovinMessage>();
            for (int i = 0; i < json.Count; i++) messages.Add(MovinDecoder.DecodeJson(json[i]));
            Drive(messages, json, "json");
        }

        [MovinTest]
        public static void AvatarsRunOutThenSpawn()
        {
            var messages = MovinDecoder.DecodeBinaryStream(SampleBytes());
            var only = new RecordingAvatar();
            var limited = new MovinPeople(new IMovinPersonAvatar[] { only });
            int maxUnassigned = 0;
            foreach (var m in messages) { limited.Handle(m); maxUnassigned = Math.Max(maxUnassigned, limited.Unassigned); }
            Check.Equal(1, maxUnassigned, "the second person has no avatar");
            Check.True(only.Poses.TrueForAll(p => p.Person == 1), "the one avatar shows person 1 only");
            var spawned = new List<RecordingAvatar>();
            var spawning = new MovinPeople(null, id => { var r = new RecordingAvatar(); spawned.Add(r); return r; });
            foreach (var m in messages) spawning.Handle(m);
            Check.Equal(2, spawned.Count, "one avatar spawned per person");
        }

        [MovinTest]
        public static void Version2BadInputIsNamed()
        {
            var data = SampleBytes();
            int skeletonLength = 12 + (int)BitConverter.ToUInt32(data, 8);
            var enter = new byte[12 + BitConverter.ToUInt32(data, skeletonLength + 8)];
            Array.Copy(data, skeletonLength, enter, 0, enter.Length);
            Check.Equal(MovinMessageKind.Enter, MovinDecoder.DecodeBinary(enter).Kind, "an enter message");
            var v1 = (byte[])enter.Clone();
            v1[4] = 1;
            Check.Throws<MovinProtocolException>(() => MovinDecoder.DecodeBinary(v1), "needs version 2", "enter on version 1");
            var v3 = (byte[])enter.Clone();
            v3[4] = 3;
            Check.Throws<MovinProtocolException>(() => MovinDecoder.DecodeBinary(v3), "unsupported version 3", "version 3");
            Check.Throws<MovinProtocolException>(
                () => MovinDecoder.DecodeJson("{\"type\":\"leave\",\"seq\":1,\"timestamp\":0,\"person\":0}"), "person must be", "person 0");
        }
    }
}
