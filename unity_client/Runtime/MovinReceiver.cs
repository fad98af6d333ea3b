using Movin.Client.Core;
using UnityEngine;

namespace Movin.Client
{
    /// Receives a MOVIN pose stream; the socket runs on a background thread (Core's MovinClient),
    /// and Update() samples the newest poses on the main thread for MovinAvatarDriver.
    [AddComponentMenu("MOVIN/Movin Receiver")]
    [DefaultExecutionOrder(-100)]
    [DisallowMultipleComponent]
    public sealed class MovinReceiver : MonoBehaviour
    {
        [SerializeField, Tooltip("Pose stream URL: ws://HOST:PORT/ws/pose/SENSOR?format=binary")]
        string _url = "ws://127.0.0.1:8000/ws/pose/demo?format=binary";

        [SerializeField, Tooltip("Render this far behind the newest frame, seconds (20 Hz frames: 0.1 = two frames)")]
        [Range(0f, 0.5f)]
        float _playoutDelay = 0.1f;

        [SerializeField, Tooltip("Auto: a 60 Hz stream (?rate=60) plays at most one frame late, the 20 Hz stream PlayoutDelay late")]
        MovinPlayoutMode _playoutMode = MovinPlayoutMode.Auto;

        [SerializeField, Tooltip("Display-rate streams: render this far behind the newest frame, seconds (at most one frame)")]
        [Range(0f, 0.05f)]
        float _displayDelay = (float)MovinPlayout.DefaultDisplayDelay;

        [SerializeField, Tooltip("Tell the server, twice a second, how long a pose took from the server to the screen")]
        bool _reportApplied = true;

        [SerializeField, Tooltip("A version-2 stream (&v=2): the person id whose poses this receiver keeps (0: every pose; a version-1 stream has one person)")]
        [Min(0)]
        int _person;

        [SerializeField, Tooltip("Reconnect after a failure, with exponential backoff")]
        bool _reconnect = true;

        [SerializeField, Tooltip("Longest wait between reconnection attempts, seconds")]
        [Min(0.5f)]
        float _maxBackoff = 10f;

        MovinClient _client;
        MovinPose _pose;
        MovinSkeleton _skeleton;
        int _skeletonVersion = -1;
        bool _hasPose;
        string _configError = "";
        double _poseToApplyMs = double.NaN, _lastReport;

        public string Url { get { return _url; } }
        /// The person this receiver is bound to on a version-2 stream; set it before Connect.
        public uint Person { get { return (uint)_person; } set { _person = (int)value; } }
        public float PlayoutDelay { get { return _playoutDelay; } set { _playoutDelay = Mathf.Clamp(value, 0f, 0.5f); } }
        public MovinPlayoutMode PlayoutMode { get { return _playoutMode; } set { _playoutMode = value; } }
        /// The delay in force, seconds: PlayoutDelay, or the display delay on a display-rate stream.
        public double EffectiveDelay
        {
            get { return MovinPlayout.Delay(_playoutMode, _skeleton == null ? 0.0 : _skeleton.Fps, _playoutDelay, _displayDelay); }
        }
        /// Pose-to-apply of the last shown pose, ms (NaN on the plain stream, which has no server times).
        public double PoseToApplyMs { get { return _poseToApplyMs; } }

        public MovinConnectionState State { get { return _client == null ? MovinConnectionState.Stopped : _client.State; } }
        public string LastError { get { return _configError.Length > 0 ? _configError : _client == null ? "" : _client.LastError; } }
        /// The server's ingest-to-pose latency of the newest frame, ms (NaN before the first).
        public float PipelineLatencyMs { get { return _client == null ? float.NaN : _client.PipelineLatencyMs; } }
        /// Seconds since the newest frame arrived.
        public double LastPoseAge { get { return _client == null ? double.PositiveInfinity : _client.LastPoseAge; } }
        /// Smoothed seconds between arrivals (0.05 at 20 Hz).
        public double FrameInterval { get { return _client == null ? double.NaN : _client.FrameInterval; } }
        public long FramesReceived { get { return _client == null ? 0 : _client.FramesReceived; } }
        public long FramesDropped { get { return _client == null ? 0 : _client.FramesDropped; } }
        public long MessagesRejected { get { return _client == null ? 0 : _client.MessagesRejected; } }

        /// The stream's skeleton (null until it arrives) and a counter that changes with it.
        public MovinSkeleton Skeleton { get { return _skeleton; } }
        public int SkeletonVersion { get { return _skeletonVersion; } }

        /// The pose for this frame (stream frame, interpolated), valid when HasPose.
        public MovinPose Pose { get { return _pose; } }
        public bool HasPose { get { return _hasPose; } }

        /// Connects (or reconnects) to url.
        public void Connect(string url)
        {
            _url = url;
            Disconnect();
            Connect();
        }

        public void Connect()
        {
            Disconnect();
            try
            {
                _client = new MovinClient(_url) { Reconnect = _reconnect, BackoffMaxSeconds = _maxBackoff, Person = (uint)_person };
                _configError = "";
                _client.Start();
            }
            catch (System.ArgumentException e)
            {
                _configError = e.Message;
                Debug.LogWarning("MOVIN: " + e.Message, this);
            }
        }

        public void Disconnect()
        {
            if (_client != null)
            {
                _client.Stop();
                _client = null;
            }
            _hasPose = false;
        }

        void OnEnable() { Connect(); }

        void OnDisable() { Disconnect(); }

        void OnValidate()
        {
            _playoutDelay = Mathf.Clamp(_playoutDelay, 0f, 0.5f);
            _displayDelay = Mathf.Clamp(_displayDelay, 0f, 0.05f);
            _maxBackoff = Mathf.Max(0.5f, _maxBackoff);
            try { MovinClient.ParseUrl(_url); _configError = ""; }
            catch (System.ArgumentException e) { _configError = e.Message; }
        }

        void Update()
        {
            if (_client == null) return;
            int version;
            var skeleton = _client.GetSkeleton(out version);
            if (version != _skeletonVersion)
            {
                _skeleton = skeleton;
                _skeletonVersion = version;
                _pose = skeleton == null ? null : MovinPose.Allocate(skeleton.JointCount);
                _hasPose = false;
            }
            if (_pose == null) return;
            bool sampled = _client.Sample(EffectiveDelay, _pose);
            _hasPose = sampled || _hasPose;
            if (!sampled || !_pose.Stamp.HasStamp) return;
            _poseToApplyMs = (MovinClient.WallNow - _pose.Stamp.ServerPose) * 1000.0;
            double now = _client.Now;
            if (_reportApplied && now - _lastReport >= 0.5 && _client.ReportApplied(_pose.Seq, _poseToApplyMs))
                _lastReport = now;
        }
    }
}
