// The pose-stream connection without UnityEngine: a background thread that only receives,
// decodes and enqueues under a lock; readers on any thread sample or drain under the same lock.
using System;
using System.Collections.Generic;
using System.Diagnostics;
using System.IO;
using System.Net.WebSockets;
using System.Text;
using System.Threading;

namespace Movin.Client.Core
{
    public enum MovinConnectionState { Stopped, Connecting, Connected, Streaming, WaitingToReconnect }

    /// The result of a one-shot connection test.
    public sealed class MovinProbeResult
    {
        public bool Ok;
        public string Message;
        public override string ToString() { return (Ok ? "OK: " : "FAILED: ") + Message; }
    }

    public sealed class MovinClient : IDisposable
    {
        /// Messages bigger than this are refused (the connection is dropped and retried).
        public const int MaxMessageBytes = 4 << 20;
        /// The largest seq gap counted as dropped frames (an hour at 20 Hz).
        public const uint MaxSeqGap = 72000;

        readonly object _gate = new object();
        readonly PoseBuffer _buffer;
        readonly StreamClock _clock = new StreamClock();
        readonly Queue<MovinPose> _queue = new Queue<MovinPose>();
        readonly int _queueCapacity;
        readonly Stopwatch _watch = Stopwatch.StartNew();
        readonly Uri _uri;

        Thread _thread;
        CancellationTokenSource _cts;
        ClientWebSocket _socket;

        // Guarded by _gate.
        MovinConnectionState _state = MovinConnectionState.Stopped;
        MovinSkeleton _skeleton;
        int _skeletonVersion;
        string _lastError = "";
        long _framesReceived, _framesDropped, _messagesRejected, _queueOverflows;
        bool _haveSeq, _reporting;
        uint _lastSeq;
        float _pipelineLatencyMs = float.NaN;
        double _lastPoseLocal = double.NaN, _frameInterval = double.NaN;

        /// Reconnect after a failure or close, with exponential backoff (default true).
        public bool Reconnect = true;
        public double BackoffInitialSeconds = 0.5, BackoffMaxSeconds = 10.0;
        public double ConnectTimeoutSeconds = 5.0;
        /// On a version-2 stream (?v=2), the one person whose poses this client keeps; 0 keeps
        /// every pose (a version-1 stream has one person). MovinPeople drives one avatar per person.
        public uint Person;

        public MovinClient(string url, int bufferCapacity = 64, int queueCapacity = 256)
        {
            _uri = ParseUrl(url);
            _buffer = new PoseBuffer(bufferCapacity);
            if (queueCapacity < 1) throw new ArgumentOutOfRangeException("queueCapacity", queueCapacity, "need at least 1");
            _queueCapacity = queueCapacity;
        }

        /// A ws:// or wss:// URL, or an ArgumentException naming what is wrong with it.
        public static Uri ParseUrl(string url)
        {
            Uri uri;
            if (string.IsNullOrEmpty(url) || !Uri.TryCreate(url, UriKind.Absolute, out uri))
                throw new ArgumentException("not an absolute URL: '" + url + "'");
            if (uri.Scheme != "ws" && uri.Scheme != "wss")
                throw new ArgumentException("pose-stream URL must start with ws:// or wss://, got '" + url + "'");
            return uri;
        }

        public string Url { get { return _uri.ToString(); } }

        /// Seconds on this client's monotonic clock.
        public double Now { get { return _watch.Elapsed.TotalSeconds; } }

        public MovinConnectionState State { get { lock (_gate) return _state; } }
        public string LastError { get { lock (_gate) return _lastError; } }
        public long FramesReceived { get { lock (_gate) return _framesReceived; } }
        /// Frames the server produced that never arrived here (gaps in seq).
        public long FramesDropped { get { lock (_gate) return _framesDropped; } }
        public long MessagesRejected { get { lock (_gate) return _messagesRejected; } }
        /// Poses dropped from the DrainPoses queue because nobody drained it in time.
        public long QueueOverflows { get { lock (_gate) return _queueOverflows; } }
        /// The server's ingest-to-pose latency of the newest frame (its "total" stage), ms.
        public float PipelineLatencyMs { get { lock (_gate) return _pipelineLatencyMs; } }
        /// Smoothed seconds between pose arrivals (NaN before two have arrived).
        public double FrameInterval { get { lock (_gate) return _frameInterval; } }

        /// Seconds since the newest pose arrived (infinity before the first).
        public double LastPoseAge
        {
            get { lock (_gate) return double.IsNaN(_lastPoseLocal) ? double.PositiveInfinity : Now - _lastPoseLocal; }
        }

        /// The newest skeleton and a counter that changes whenever a new one arrives.
        public MovinSkeleton GetSkeleton(out int version)
        {
            lock (_gate) { version = _skeletonVersion; return _skeleton; }
        }

        public bool IsRunning { get { return _thread != null && _thread.IsAlive; } }

        public void Start()
        {
            if (IsRunning) return;
            _cts = new CancellationTokenSource();
            var token = _cts.Token;
            _thread = new Thread(() => Run(token)) { IsBackground = true, Name = "MOVIN pose stream" };
            _thread.Start();
        }

        public void Stop()
        {
            if (_cts == null) return;
            _cts.Cancel();
            ClientWebSocket socket;
            lock (_gate) socket = _socket;
            if (socket != null)
            {
                try { socket.Abort(); } catch (Exception) { }
            }
            // A thread stuck in a blocking call past the timeout still holds the token: leave it undisposed.
            bool joined = _thread == null || _thread.Join(2000);
            if (joined) _cts.Dispose();
            _cts = null;
            _thread = null;
            lock (_gate) _state = MovinConnectionState.Stopped;
        }

        public void Dispose() { Stop(); }

        /// The pose at (now - delaySeconds) in stream time, interpolated; false before any pose.
        public bool Sample(double delaySeconds, MovinPose result)
        {
            lock (_gate)
            {
                if (_buffer.Count == 0 || !_clock.IsSynced) return false;
                return _buffer.Sample(_clock.ToStreamTime(Now) - delaySeconds, result);
            }
        }

        /// Moves every pose received since the last call into poses (oldest first); returns how many.
        public int DrainPoses(List<MovinPose> poses)
        {
            lock (_gate)
            {
                int n = _queue.Count;
                while (_queue.Count > 0) poses.Add(_queue.Dequeue());
                return n;
            }
        }

        /// Tells the server when a pose was shown: pose-to-apply, ms from the pose's server_time.pose
        /// (a stamped stream) to now, on the same wall clock. At most one report in flight; false
        /// when not connected or one is still being sent. Allocates: call it a few times a second.
        public bool ReportApplied(uint seq, double poseToApplyMs)
        {
            if (double.IsNaN(poseToApplyMs) || double.IsInfinity(poseToApplyMs) || poseToApplyMs < 0) return false;
            ClientWebSocket socket;
            lock (_gate)
            {
                socket = _socket;
                if (socket == null || _state != MovinConnectionState.Streaming || _reporting) return false;
                _reporting = true;
            }
            var text = "{\"type\":\"applied\",\"seq\":" + seq + ",\"pose_to_apply_ms\":"
                + poseToApplyMs.ToString("0.###", System.Globalization.CultureInfo.InvariantCulture) + "}";
            try
            {
                socket.SendAsync(new ArraySegment<byte>(Encoding.UTF8.GetBytes(text)), WebSocketMessageType.Text, true,
                    CancellationToken.None).ContinueWith(t => { lock (_gate) _reporting = false; });
                return true;
            }
            catch (Exception)
            {
                lock (_gate) _reporting = false;
                return false;
            }
        }

        /// Seconds since 1970 on this machine's wall clock (the server stamps with the same kind).
        public static double WallNow { get { return (DateTime.UtcNow - Epoch).TotalSeconds; } }
        static readonly DateTime Epoch = new DateTime(1970, 1, 1, 0, 0, 0, DateTimeKind.Utc);

        void SetState(MovinConnectionState state) { lock (_gate) _state = state; }
        void SetError(string error) { lock (_gate) _lastError = error; }

        void Run(CancellationToken token)
        {
            var backoff = new Backoff(BackoffInitialSeconds, BackoffMaxSeconds);
            var buffer = new byte[64 * 1024];
            while (!token.IsCancellationRequested)
            {
                SetState(MovinConnectionState.Connecting);
                var socket = new ClientWebSocket();
                lock (_gate) _socket = socket;
                try
                {
                    Connect(socket, _uri, ConnectTimeoutSeconds, token);
                    SetState(MovinConnectionState.Connected);
                    var message = new MemoryStream();
                    while (!token.IsCancellationRequested)
                    {
                        WebSocketMessageType type;
                        if (!ReceiveMessage(socket, buffer, message, token, out type))
                        {
                            SetError("server closed the connection");
                            break;
                        }
                        if (Handle(type, message.GetBuffer(), (int)message.Length)) backoff.Reset();
                    }
                }
                catch (Exception e)
                {
                    if (!token.IsCancellationRequested) SetError(Describe(e));
                }
                finally
                {
                    lock (_gate) _socket = null;
                    socket.Dispose();
                }
                if (token.IsCancellationRequested || !Reconnect) break;
                SetState(MovinConnectionState.WaitingToReconnect);
                if (token.WaitHandle.WaitOne(TimeSpan.FromSeconds(backoff.NextDelay()))) break;
            }
            SetState(MovinConnectionState.Stopped);
        }

        static void Connect(ClientWebSocket socket, Uri uri, double timeoutSeconds, CancellationToken token)
        {
            using (var timeout = CancellationTokenSource.CreateLinkedTokenSource(token))
            {
                timeout.CancelAfter(TimeSpan.FromSeconds(timeoutSeconds));
                try
                {
                    socket.ConnectAsync(uri, timeout.Token).GetAwaiter().GetResult();
                }
                catch (OperationCanceledException)
                {
                    if (token.IsCancellationRequested) throw;
                    throw new TimeoutException("no connection to " + uri + " within " + timeoutSeconds + " s");
                }
            }
        }

        /// Reads one whole message into message; false when the server closed the connection.
        static bool ReceiveMessage(ClientWebSocket socket, byte[] buffer, MemoryStream message,
                                   CancellationToken token, out WebSocketMessageType type)
        {
            message.SetLength(0);
            while (true)
            {
                var result = socket.ReceiveAsync(new ArraySegment<byte>(buffer), token).GetAwaiter().GetResult();
                type = result.MessageType;
                if (type == WebSocketMessageType.Close) return false;
                message.Write(buffer, 0, result.Count);
                if (message.Length > MaxMessageBytes)
                    throw new InvalidDataException("a message exceeds " + MaxMessageBytes + " bytes");
                if (result.EndOfMessage) return true;
            }
        }

        /// Decodes and stores one message; true when it was a valid skeleton or pose.
        bool Handle(WebSocketMessageType type, byte[] data, int length)
        {
            MovinMessage m;
            try
            {
                m = type == WebSocketMessageType.Binary
                    ? MovinDecoder.DecodeBinary(data, 0, length)
                    : MovinDecoder.DecodeJson(Encoding.UTF8.GetString(data, 0, length));
            }
            catch (MovinProtocolException e)
            {
                lock (_gate) { _messagesRejected++; _lastError = "bad message: " + e.Message; }
                return false;
            }
            double now = Now;
            lock (_gate)
            {
                switch (m.Kind)
                {
                    case MovinMessageKind.Skeleton:
                        _skeleton = m.Skeleton;
                        _skeletonVersion++;
                        _buffer.Clear();
                        _clock.Reset();
                        _haveSeq = false;
                        _state = MovinConnectionState.Streaming;
                        return true;
                    case MovinMessageKind.Pose:
                        if (Person != 0 && m.Pose.Person != Person) return false;
                        return StorePose(m.Pose, now);
                    case MovinMessageKind.Error:
                        _lastError = "server: " + m.Text;
                        return false;
                    default:
                        return false; // unknown types are skipped (protocol versioning rules)
                }
            }
        }

        bool StorePose(MovinPose pose, double now)
        {
            if (_skeleton == null)
            {
                _messagesRejected++;
                _lastError = "a pose arrived before the skeleton message";
                return false;
            }
            if (pose.JointCount != _skeleton.JointCount)
            {
                _messagesRejected++;
                _lastError = "pose has " + pose.JointCount + " joints, the skeleton " + _skeleton.JointCount;
                return false;
            }
            // A gap in seq is frames the server dropped for this client; a jump of more than
            // MaxSeqGap (or backwards) is a restarted session, not a drop.
            if (_haveSeq && pose.Seq > _lastSeq && pose.Seq - _lastSeq - 1 <= MaxSeqGap)
                _framesDropped += pose.Seq - _lastSeq - 1;
            _haveSeq = true;
            _lastSeq = pose.Seq;
            pose.ReceivedAt = now;
            var newest = _buffer.Newest;
            if (newest != null && pose.Timestamp < newest.Timestamp - PoseBuffer.RestartSeconds) _clock.Reset();
            if (_buffer.Push(pose)) _clock.Observe(now, pose.Timestamp);
            _queue.Enqueue(pose);
            while (_queue.Count > _queueCapacity) { _queue.Dequeue(); _queueOverflows++; }
            _framesReceived++;
            _pipelineLatencyMs = pose.TotalLatencyMs;
            if (!double.IsNaN(_lastPoseLocal))
            {
                double dt = now - _lastPoseLocal;
                _frameInterval = double.IsNaN(_frameInterval) ? dt : _frameInterval + 0.1 * (dt - _frameInterval);
            }
            _lastPoseLocal = now;
            return true;
        }

        static string Describe(Exception e)
        {
            while (e.InnerException != null && (e is AggregateException || e is WebSocketException)) e = e.InnerException;
            return e.GetType().Name + ": " + e.Message;
        }

        /// Connects once, waits for the skeleton and a first pose, and says what it found.
        public static MovinProbeResult Probe(string url, double timeoutSeconds = 3.0)
        {
            Uri uri;
            try { uri = ParseUrl(url); }
            catch (ArgumentException e) { return new MovinProbeResult { Ok = false, Message = e.Message }; }
            var watch = Stopwatch.StartNew();
            using (var cts = new CancellationTokenSource(TimeSpan.FromSeconds(timeoutSeconds)))
            using (var socket = new ClientWebSocket())
            {
                try
                {
                    socket.ConnectAsync(uri, cts.Token).GetAwaiter().GetResult();
                    var buffer = new byte[64 * 1024];
                    var message = new MemoryStream();
                    MovinSkeleton skeleton = null;
                    while (true)
                    {
                        WebSocketMessageType type;
                        if (!ReceiveMessage(socket, buffer, message, cts.Token, out type))
                            return new MovinProbeResult { Ok = false, Message = "server closed the connection" };
                        byte[] data = message.GetBuffer();
                        int length = (int)message.Length;
                        var m = type == WebSocketMessageType.Binary
                            ? MovinDecoder.DecodeBinary(data, 0, length)
                            : MovinDecoder.DecodeJson(Encoding.UTF8.GetString(data, 0, length));
                        if (m.Kind == MovinMessageKind.Error)
                            return new MovinProbeResult { Ok = false, Message = "server: " + m.Text };
                        if (m.Kind == MovinMessageKind.Skeleton) skeleton = m.Skeleton;
                        if (m.Kind == MovinMessageKind.Pose && skeleton != null)
                        {
                            try { socket.CloseAsync(WebSocketCloseStatus.NormalClosure, "probe done", CancellationToken.None).Wait(500); }
                            catch (Exception) { }
                            return new MovinProbeResult
                            {
                                Ok = true,
                                Message = skeleton.JointCount + " joints at " + skeleton.Fps + " fps, first pose seq "
                                          + m.Pose.Seq + " after " + (int)watch.Elapsed.TotalMilliseconds + " ms",
                            };
                        }
                    }
                }
                catch (OperationCanceledException)
                {
                    return new MovinProbeResult { Ok = false, Message = "no skeleton and pose within " + timeoutSeconds + " s" };
                }
                catch (MovinProtocolException e)
                {
                    return new MovinProbeResult { Ok = false, Message = "bad message: " + e.Message };
                }
                catch (Exception e)
                {
                    return new MovinProbeResult { Ok = false, Message = Describe(e) };
                }
            }
        }
    }
}
