// An engine-free MOVIN pose-stream client: prints one line per decoded frame.
//   mcs -out:movin-console.exe Runtime/Core/*.cs Samples~/Console/Program.cs
//   mono movin-console.exe ws://127.0.0.1:8000/ws/pose/demo?format=binary --frames 100
using System;
using System.Collections.Generic;
using System.Globalization;
using System.Text;
using System.Threading;
using Movin.Client.Core;

namespace Movin.Client.Samples
{
    public static class MovinConsole
    {
        const string Usage = "usage: movin-console URL [--frames N] [--timeout SECONDS]\n"
                             + "  URL       the pose stream, e.g. ws://127.0.0.1:8000/ws/pose/demo?format=binary\n"
                             + "  --frames  exit after N frames (default: run until Ctrl+C)\n"
                             + "  --timeout give up after SECONDS (default: none)";

        static string F(float v) { return v.ToString("G9", CultureInfo.InvariantCulture); }
        static string D(double v) { return MovinJson.FormatDouble(v); }

        public static int Main(string[] args)
        {
            if (args.Length == 0 || args[0] == "-h" || args[0] == "--help")
            {
                Console.Error.WriteLine(Usage);
                return args.Length == 0 ? 2 : 0;
            }
            string url = args[0];
            long frames = long.MaxValue;
            double timeout = double.PositiveInfinity;
            for (int i = 1; i < args.Length; i++)
            {
                if (args[i] == "--frames" && i + 1 < args.Length && long.TryParse(args[i + 1], out frames) && frames > 0) { i++; continue; }
                if (args[i] == "--timeout" && i + 1 < args.Length
                    && double.TryParse(args[i + 1], NumberStyles.Float, CultureInfo.InvariantCulture, out timeout) && timeout > 0) { i++; continue; }
                Console.Error.WriteLine("movin-console: bad argument '" + args[i] + "'\n" + Usage);
                return 2;
            }

            MovinClient client;
            try { client = new MovinClient(url); }
            catch (ArgumentException e)
            {
                Console.Error.WriteLine("movin-console: " + e.Message);
                return 2;
            }
            bool stop = false;
            Console.CancelKeyPress += (sender, e) => { e.Cancel = true; stop = true; };
            client.Start();
            var poses = new List<MovinPose>();
            var line = new StringBuilder();
            long printed = 0;
            int skeletonVersion = 0;
            string lastError = "";
            while (!stop && printed < frames && client.Now < timeout)
            {
                int version;
                var s = client.GetSkeleton(out version);
                if (version != skeletonVersion && s != null)
                {
                    skeletonVersion = version;
                    Console.WriteLine("skeleton joints=" + s.JointCount + " fps=" + D(s.Fps) + " root=" + s.JointNames[0]);
                }
                string error = client.LastError;
                if (error != lastError && error.Length > 0) Console.Error.WriteLine("movin-console: " + error);
                lastError = error;
                poses.Clear();
                client.DrainPoses(poses);
                foreach (var p in poses)
                {
                    if (printed >= frames) break;
                    line.Length = 0;
                    double rotationSum = 0.0;
                    for (int j = 0; j < p.JointCount; j++)
                    {
                        rotationSum += p.Rotations[j].x; rotationSum += p.Rotations[j].y;
                        rotationSum += p.Rotations[j].z; rotationSum += p.Rotations[j].w;
                    }
                    var q = p.Rotations[0];
                    var unityRoot = MovinCoordinates.ToUnity(p.RootPosition);
                    line.Append("frame seq=").Append(p.Seq)
                        .Append(" t=").Append(D(p.Timestamp))
                        .Append(" root=").Append(F(p.RootPosition.x)).Append(',').Append(F(p.RootPosition.y)).Append(',').Append(F(p.RootPosition.z))
                        .Append(" rot0=").Append(F(q.x)).Append(',').Append(F(q.y)).Append(',').Append(F(q.z)).Append(',').Append(F(q.w))
                        .Append(" contacts=").Append(F(p.ContactLeft)).Append(',').Append(F(p.ContactRight))
                        .Append(" rotsum=").Append(D(rotationSum))
                        .Append(" latency_ms=").Append(F(p.TotalLatencyMs))
                        .Append(" unity_root=").Append(F(unityRoot.x)).Append(',').Append(F(unityRoot.y)).Append(',').Append(F(unityRoot.z));
                    Console.WriteLine(line.ToString());
                    printed++;
                }
                Console.Out.Flush();
                if (printed < frames) Thread.Sleep(5);
            }
            long dropped = client.FramesDropped;
            client.Stop();
            Console.Error.WriteLine("movin-console: " + printed + " frames, " + dropped + " dropped by the server for this client");
            return printed > 0 && (frames == long.MaxValue || printed >= frames) ? 0 : 1;
        }
    }
}
