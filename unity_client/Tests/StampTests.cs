// The stamped sample (tests/fixtures/pose_stamped_sample.*), and the playout modes.
using System;
using System.IO;
using Movin.Client.Core;

namespace Movin.Client.Tests
{
    public static class StampTests
    {
        static JsonValue SampleJson() { return MovinJson.Parse(File.ReadAllText(Path.Combine(TestRunner.FixturesDir, "pose_stamped_sample.json"))); }

        static void ExpectStamp(JsonValue e, MovinPose p, string what)
        {
            Check.True(p.Stamp.HasStamp, what + " has a stamp");
            Check.Equal(e.Get("rate").Number, p.Stamp.Rate, what + " rate");
            Check.Equal(e.Get("predicted").Bool, p.Stamp.Predicted, what + " predicted");
            Check.Equal(e.Get("corrected").Bool, p.Stamp.Corrected, what + " corrected");
            Check.Equal((uint)e.Get("source_seq").Number, p.Stamp.SourceSeq, what + " source_seq");
            Check.Equal(e.Get("source_timestamp").Number, p.Stamp.SourceTimestamp, what + " source_timestamp");
            Check.Exact((float)e.Get("horizon_ms").Number, p.Stamp.HorizonMs, what + " horizon_ms");
            var t = e.Get("server_time");
            Check.Equal(t.Get("received").Number, p.Stamp.ServerReceived, what + " received");
            Check.Equal(t.Get("pose").Number, p.Stamp.ServerPose, what + " pose");
            Check.Equal(t.Get("out").Number, p.Stamp.ServerOut, what + " out");
            Check.Equal((uint)e.Get("seq").Number, p.Seq, what + " seq");
            Check.Equal(e.Get("timestamp").Number, p.Timestamp, what + " timestamp");
            Check.Exact((float)e.Get("rotations")[3][1].Number, p.Rotations[3].y, what + " a rotation");
        }

        [MovinTest]
        public static void StampedBinarySampleDecodesToTheJsonValues()
        {
            var messages = MovinDecoder.DecodeBinaryStream(File.ReadAllBytes(Path.Combine(TestRunner.FixturesDir, "pose_stamped_sample.bin")));
            var expected = SampleJson();
            Check.Equal(expected.Count, messages.Count, "message count");
            for (int i = 0; i < messages.Count; i++)
            {
                Check.Equal(MovinMessageKind.Pose, messages[i].Kind, "kind " + i);
                ExpectStamp(expected[i], messages[i].Pose, "binary " + i);
            }
        }

        [MovinTest]
        public static void StampedJsonDecodesToTheSameValues()
        {
            var expected = SampleJson();
            for (int i = 0; i < expected.Count; i++)
            {
                var m = MovinDecoder.DecodeJson(expected[i]);
                ExpectStamp(expected[i], m.Pose, "json " + i);
            }
        }

        [MovinTest]
        public static void PlainPosesHaveNoStamp()
        {
            var messages = MovinDecoder.DecodeBinaryStream(File.ReadAllBytes(Path.Combine(TestRunner.FixturesDir, "pose_sample.bin")));
            for (int i = 1; i < messages.Count; i++) Check.True(!messages[i].Pose.Stamp.HasStamp, "plain pose " + i);
        }

        [MovinTest]
        public static void UnknownStampFlagsAreRefused()
        {
            var data = File.ReadAllBytes(Path.Combine(TestRunner.FixturesDir, "pose_stamped_sample.bin"));
            data[MovinDecoder.HeaderSize + 4] = 0x80;
            Check.Throws<MovinProtocolException>(() => MovinDecoder.DecodeBinaryAt(data, 0, data.Length, out int next),
                "unknown stamp flags 0x80", "stamp flags");
        }

        [MovinTest]
        public static void PlayoutIsTwoSensorFramesOrOneDisplayFrame()
        {
            // Auto: the 20 Hz stream keeps today's 100 ms; a 60 Hz stream plays at most one frame late.
            Check.Near(0.1, MovinPlayout.Delay(MovinPlayoutMode.Auto, 20, 0.1, MovinPlayout.DefaultDisplayDelay), 1e-12, "20 Hz auto");
            Check.Near(1.0 / 60, MovinPlayout.Delay(MovinPlayoutMode.Auto, 60, 0.1, MovinPlayout.DefaultDisplayDelay), 1e-12, "60 Hz auto");
            Check.Near(1.0 / 60, MovinPlayout.Delay(MovinPlayoutMode.Auto, 60, 0.1, 0.05), 1e-12, "capped at one frame");
            Check.Near(0.004, MovinPlayout.Delay(MovinPlayoutMode.DisplayRate, 60, 0.1, 0.004), 1e-12, "shorter is kept");
            Check.Near(0.1, MovinPlayout.Delay(MovinPlayoutMode.Interpolated, 60, 0.1, 0.004), 1e-12, "forced interpolated");
            Check.Near(1.0 / 20, MovinPlayout.Delay(MovinPlayoutMode.DisplayRate, 20, 0.1, 0.5), 1e-12, "one 20 Hz frame");
            Check.True(MovinPlayout.IsDisplayRate(MovinPlayoutMode.Auto, 60) && !MovinPlayout.IsDisplayRate(MovinPlayoutMode.Auto, 20), "auto");
        }

        [MovinTest]
        public static void ADisplayRateBufferShowsTheNewestStepOneFrameLate()
        {
            // Steps every 1/60 s: sampled one step behind the newest, the pose is the step before it
            var buffer = new PoseBuffer(8);
            for (int i = 0; i < 6; i++)
            {
                var p = MovinPose.Allocate(1);
                p.Timestamp = 10.0 + i / 60.0;
                p.RootPosition = new Vec3(i, 0, 0);
                p.Rotations[0] = new Quat(0, 0, 0, 1);
                p.Stamp = new MovinStamp { HasStamp = true, SourceSeq = (uint)(i / 3), Rate = 60 };
                buffer.Push(p);
            }
            var result = MovinPose.Allocate(1);
            double delay = MovinPlayout.Delay(MovinPlayoutMode.Auto, 60, 0.1, MovinPlayout.DefaultDisplayDelay);
            Check.True(buffer.Sample(10.0 + 5 / 60.0 - delay, result), "sampled");
            Check.Near(4.0, result.RootPosition.x, 1e-4, "the step before the newest");
            Check.Equal(1u, result.Stamp.SourceSeq, "its source frame");
        }
    }
}
