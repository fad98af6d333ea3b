using System.Threading.Tasks;
using Movin.Client.Core;
using UnityEditor;
using UnityEngine;

namespace Movin.Client.Editor
{
    /// The receiver's inspector: live connection state, and a one-shot "Test connection".
    [CustomEditor(typeof(MovinReceiver))]
    public sealed class MovinReceiverEditor : UnityEditor.Editor
    {
        Task<MovinProbeResult> _probe;
        string _probeText = "";

        public override bool RequiresConstantRepaint()
        {
            return EditorApplication.isPlaying || (_probe != null && !_probe.IsCompleted);
        }

        public override void OnInspectorGUI()
        {
            DrawDefaultInspector();
            var receiver = (MovinReceiver)target;

            EditorGUILayout.Space();
            EditorGUILayout.LabelField("Connection", receiver.State.ToString());
            if (EditorApplication.isPlaying)
            {
                EditorGUILayout.LabelField("Frames received", receiver.FramesReceived.ToString());
                EditorGUILayout.LabelField("Frames dropped", receiver.FramesDropped.ToString());
                EditorGUILayout.LabelField("Rejected messages", receiver.MessagesRejected.ToString());
                EditorGUILayout.LabelField("Pipeline latency", Ms(receiver.PipelineLatencyMs));
                EditorGUILayout.LabelField("Playout delay", Ms((float)(receiver.EffectiveDelay * 1000.0)));
                EditorGUILayout.LabelField("Pose to apply", Ms((float)receiver.PoseToApplyMs));
                EditorGUILayout.LabelField("Frame interval", Ms((float)(receiver.FrameInterval * 1000.0)));
                EditorGUILayout.LabelField("Last frame age", Ms((float)(receiver.LastPoseAge * 1000.0)));
                var skeleton = receiver.Skeleton;
                EditorGUILayout.LabelField("Skeleton", skeleton == null ? "(waiting)" : skeleton.JointCount + " joints, " + skeleton.Fps + " fps");
            }
            if (receiver.LastError.Length > 0) EditorGUILayout.HelpBox(receiver.LastError, MessageType.Warning);

            bool running = _probe != null && !_probe.IsCompleted;
            GUI.enabled = !running;
            if (GUILayout.Button(running ? "Testing..." : "Test connection"))
            {
                string url = receiver.Url;
                _probeText = "";
                _probe = Task.Run(() => MovinClient.Probe(url, 3.0));
            }
            GUI.enabled = true;
            if (_probe != null && _probe.IsCompleted && _probeText.Length == 0) _probeText = _probe.Result.ToString();
            if (_probeText.Length > 0)
                EditorGUILayout.HelpBox(_probeText, _probe.Result.Ok ? MessageType.Info : MessageType.Error);
        }

        static string Ms(float ms) { return float.IsNaN(ms) || float.IsInfinity(ms) ? "-" : ms.ToString("0.0") + " ms"; }
    }
}
