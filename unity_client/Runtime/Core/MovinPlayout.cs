// How far behind the stream the avatar plays: two 20 Hz frames for the sensor's stream, at most
// one frame for a display-rate (?rate=60) stream, whose forecast steps need no wait for the next frame.
using System;

namespace Movin.Client.Core
{
    public enum MovinPlayoutMode
    {
        /// DisplayRate for a stream of 50 fps or more (its skeleton message's fps), else Interpolated.
        Auto,
        /// Interpolate between the sensor's frames, PlayoutDelay behind (0.1 s: two 20 Hz frames).
        Interpolated,
        /// Play a display-rate stream at most one of its frames behind.
        DisplayRate,
    }

    public static class MovinPlayout
    {
        public const double DefaultInterpolatedDelay = 0.1;
        public const double DefaultDisplayDelay = 1.0 / 60.0;
        public const double DisplayRateFps = 50.0;

        /// Whether the mode plays the stream as a display-rate one.
        public static bool IsDisplayRate(MovinPlayoutMode mode, double streamFps)
        {
            return mode == MovinPlayoutMode.DisplayRate || (mode == MovinPlayoutMode.Auto && streamFps >= DisplayRateFps);
        }

        /// The playout delay, seconds: interpolatedDelay, or displayDelay capped at one stream frame.
        public static double Delay(MovinPlayoutMode mode, double streamFps, double interpolatedDelay, double displayDelay)
        {
            if (!IsDisplayRate(mode, streamFps)) return Math.Max(0.0, interpolatedDelay);
            double frame = streamFps > 0 ? 1.0 / streamFps : DefaultDisplayDelay;
            return Math.Min(Math.Max(0.0, displayDelay), frame);
        }
    }
}
