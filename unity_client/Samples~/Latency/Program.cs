// movin-latency: the Unity client's core in a 60 fps render loop, without Unity, for scripts/latency.py.
// Usage: mono movin-latency.exe URL SECONDS [auto|interpolated|display] [PLAYOUT_DELAY_S]
// Prints one line per received pose ("M wall_received seq timestamp source_seq") and one per rendered
// frame ("R wall_rendered sampled_stream_time source_seq"), wall = seconds since 1970, then "done N".
using System;
using System.Collections.Generic;
using System.Diagnostics;
using System.Globalization;
using System.Text;
using System.Threading;
using Movin.Client.Core;

namespace Movin.Client.Samples
{
    public static class LatencyProgram
    {
        static string D(double v) { return v.ToString("R", CultureInfo.InvariantCulture); }

        public static int Main(string[] args)
        {
            if (args.Length < 2)
            {
                Console.Error.WriteLine("usage: movin-latency URL SECONDS [auto|interpolated|display] [PLAYOUT_DELAY_S]");
                return 2;
            }
            double seconds = double.Parse(args[1], CultureInfo.InvariantCulture);
            var mode = MovinPlayoutMode.Auto;
            if (args.Length > 2 && args[2] == "interpolated") mode = MovinPlayoutMode.Interpolated;
            if (args.Length > 2 && args[2] == "display") mode = MovinPlayoutMode.DisplayRate;
            double playout = args.Length > 3 ? double.Parse(args[3], CultureInfo.InvariantCulture) : MovinPlayout.DefaultInterpolatedDelay;
            var client = new MovinClient(args[0]) { Reconnect = false };
            // wall = local + offset: the client's clock (a Stopwatch) against the machine's wall clock
            double offset = MovinClient.WallNow - client.Now;
            client.Start();
            var poses = new List<MovinPose>();
            MovinPose sampled = null;
            int version = -1, renders = 0;
            var output = new StringBuilder();
            const double frame = 1.0 / 60.0;
            double start = client.Now, next = start;
            while (client.Now - start < seconds)
            {
                double wait = next - client.Now;
                if (wait > 0) Thread.Sleep(TimeSpan.FromMilliseconds(wait * 1000.0));
                next += frame;
                if (next < client.Now) next = client.Now + frame; // a late tick does not burst
                var skeleton = client.GetSkeleton(out version);
                if (skeleton != null && (sampled == null || sampled.JointCount != skeleton.JointCount))
                    sampled = MovinPose.Allocate(skeleton.JointCount);
                poses.Clear();
                client.DrainPoses(poses);
                foreach (var p in poses)
                    output.Append("M ").Append(D(p.ReceivedAt + offset)).Append(' ').Append(p.Seq).Append(' ')
                        .Append(D(p.Timestamp)).Append(' ').Append(p.Stamp.HasStamp ? (long)p.Stamp.SourceSeq : -1).Append('\n');
                if (sampled == null || skeleton == null) continue;
                double delay = MovinPlayout.Delay(mode, skeleton.Fps, playout, MovinPlayout.DefaultDisplayDelay);
                double now = client.Now;
                if (!client.Sample(delay, sampled)) continue;
                renders++;
                output.Append("R ").Append(D(now + offset)).Append(' ').Append(D(sampled.Timestamp)).Append(' ')
                    .Append(sampled.Stamp.HasStamp ? (long)sampled.Stamp.SourceSeq : -1).Append('\n');
                if (output.Length > 1 << 16) { Console.Out.Write(output.ToString()); output.Length = 0; }
            }
            client.Stop();
            Console.Out.Write(output.ToString());
            Console.Out.WriteLine("done " + renders);
            return renders > 0 ? 0 : 1;
        }
    }
}
