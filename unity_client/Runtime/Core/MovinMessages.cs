// The stream's messages as plain objects (docs/protocol.md in the MOVIN repository).
using System;

namespace Movin.Client.Core
{
    /// A message that does not follow the protocol; the text says what was wrong.
    public sealed class MovinProtocolException : Exception
    {
        public MovinProtocolException(string message) : base(message) { }
    }

    public enum MovinMessageKind { Skeleton, Pose, Error, Unknown, Enter, Leave }

    /// The stream's first message: joints, parents, rest offsets and the T-pose reference.
    public sealed class MovinSkeleton
    {
        public int Protocol;
        public string[] JointNames;
        public int[] Parents;
        /// Rest bone offsets (J), metres, stream frame.
        public Vec3[] Offsets;
        /// Local rotations (J) that pose the rest skeleton in a T-pose facing +z, stream frame.
        public Quat[] TPoseRotations;
        public double Fps;
        public string Up, Forward, Handedness, QuaternionOrder, Units;

        public int JointCount { get { return JointNames.Length; } }

        /// The index of a joint by name, or -1.
        public int IndexOf(string name) { return Array.IndexOf(JointNames, name); }
    }

    /// One pose frame, stream frame (right-handed, y up, metres, local rotations xyzw).
    public sealed class MovinPose
    {
        public uint Seq;
        /// The ingest frame's timestamp, seconds.
        public double Timestamp;
        public Vec3 RootPosition;
        public Quat[] Rotations;
        public Vec3[] Offsets;
        public float ContactLeft, ContactRight;
        public string[] LatencyStages;
        public float[] LatencyMs;
        /// Client clock (MovinClient.Now, seconds) when the message arrived; NaN for a sampled pose.
        public double ReceivedAt = double.NaN;
        /// What a stamped stream (?rate=20|60) adds; HasStamp false on the plain stream.
        public MovinStamp Stamp;
        /// Version 2: whose pose this is (ids from 1); 0 on a version-1 stream (its one person).
        public uint Person;
        /// Version 2: "tracking" (found in this frame) or "coasting"; null on a version-1 stream.
        public string PersonState;

        public int JointCount { get { return Rotations.Length; } }

        public static MovinPose Allocate(int joints)
        {
            return new MovinPose
            {
                Rotations = new Quat[joints],
                Offsets = new Vec3[joints],
                LatencyStages = new string[0],
                LatencyMs = new float[0],
            };
        }

        /// The latency of one stage in milliseconds, or NaN when the message has none.
        public float Latency(string stage)
        {
            for (int i = 0; i < LatencyStages.Length; i++)
                if (LatencyStages[i] == stage) return LatencyMs[i];
            return float.NaN;
        }

        /// The end-to-end pipeline latency: the "total" stage, else the sum of the stages.
        public float TotalLatencyMs
        {
            get
            {
                float total = Latency("total");
                if (!float.IsNaN(total)) return total;
                float sum = 0f;
                for (int i = 0; i < LatencyMs.Length; i++) sum += LatencyMs[i];
                return sum;
            }
        }

        public void CopyTo(MovinPose dst)
        {
            if (dst.Rotations.Length != Rotations.Length)
            {
                dst.Rotations = new Quat[Rotations.Length];
                dst.Offsets = new Vec3[Rotations.Length];
            }
            dst.Seq = Seq;
            dst.Timestamp = Timestamp;
            dst.RootPosition = RootPosition;
            Array.Copy(Rotations, dst.Rotations, Rotations.Length);
            Array.Copy(Offsets, dst.Offsets, Offsets.Length);
            dst.ContactLeft = ContactLeft;
            dst.ContactRight = ContactRight;
            dst.LatencyStages = LatencyStages;
            dst.LatencyMs = LatencyMs;
            dst.ReceivedAt = ReceivedAt;
            dst.Stamp = Stamp;
            dst.Person = Person;
            dst.PersonState = PersonState;
        }

        /// dst = the pose between a (t = 0) and b (t = 1): positions, offsets and contacts lerp,
        /// rotations slerp along the shorter arc, timestamp lerps; seq and latency come from b.
        public static void Interpolate(MovinPose a, MovinPose b, float t, MovinPose dst)
        {
            int joints = a.Rotations.Length;
            if (b.Rotations.Length != joints)
                throw new ArgumentException("cannot interpolate poses of " + joints + " and " + b.Rotations.Length + " joints");
            if (dst.Rotations.Length != joints)
            {
                dst.Rotations = new Quat[joints];
                dst.Offsets = new Vec3[joints];
            }
            dst.Seq = b.Seq;
            dst.Timestamp = a.Timestamp + (b.Timestamp - a.Timestamp) * t;
            dst.RootPosition = Vec3.Lerp(a.RootPosition, b.RootPosition, t);
            for (int j = 0; j < joints; j++)
            {
                dst.Rotations[j] = Quat.Slerp(a.Rotations[j], b.Rotations[j], t);
                dst.Offsets[j] = Vec3.Lerp(a.Offsets[j], b.Offsets[j], t);
            }
            dst.ContactLeft = a.ContactLeft + (b.ContactLeft - a.ContactLeft) * t;
            dst.ContactRight = a.ContactRight + (b.ContactRight - a.ContactRight) * t;
            dst.LatencyStages = b.LatencyStages;
            dst.LatencyMs = b.LatencyMs;
            dst.ReceivedAt = double.NaN;
            dst.Stamp = t > 0f ? b.Stamp : a.Stamp; // the newest frame the pose shows
            dst.Person = b.Person;
            dst.PersonState = b.PersonState;
        }
    }

    /// A stamped pose's rate, forecast flags, source frame and the server's wall-clock times
    /// (seconds since 1970, time.time() on the server). docs/protocol.md, binary type 3.
    public struct MovinStamp
    {
        public bool HasStamp;
        public double Rate;
        public bool Predicted, Corrected;
        public uint SourceSeq;
        public double SourceTimestamp;
        public float HorizonMs;
        public double ServerReceived, ServerPose, ServerOut;
    }

    /// Version 2: a person entered (Offsets: their bone offsets, J, metres) or left (Offsets null).
    public sealed class MovinPersonEvent
    {
        public uint Seq;
        public double Timestamp;
        public uint Person;
        public Vec3[] Offsets;
    }

    /// One decoded stream message: exactly one of Skeleton / Pose / Event is set, by Kind.
    public sealed class MovinMessage
    {
        public MovinMessageKind Kind;
        public MovinSkeleton Skeleton;
        public MovinPose Pose;
        /// Enter and Leave (version 2).
        public MovinPersonEvent Event;
        /// The text of an error message, or the type name of an unknown one.
        public string Text;
    }
}
