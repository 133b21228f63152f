// CocarryHandle: the thin Unity part. Everything protocol-related is in CocarryClient (plain C#).
// Put it on any GameObject; point `source` at an XR controller's Transform (or any Transform).
// Each frame it publishes that pose (converted to the station frame), reads the newest wrench and
// session state without blocking, scales a force arrow, reports a haptic amplitude, and moves the
// payload GameObject. Poses are taken relative to `stationOrigin` (the station frame's origin in
// the Unity scene; none: the world origin).
#if UNITY_5_3_OR_NEWER
using System;
using UnityEngine;

namespace Cocarry
{
    [AddComponentMenu("cocarry/Cocarry Handle")]
    public class CocarryHandle : MonoBehaviour
    {
        [Header("Session")]
        public string session = "demo";
        public string trainee = "trainee1";
        [Tooltip("Comma-separated Zenoh endpoints of the server or router, e.g. tcp/192.0.2.10:7447")]
        public string connect = "tcp/127.0.0.1:7447";
        [Tooltip("Optional: path of this trainee's Zenoh JSON5 client config (credentials, TLS)")]
        public string zenohConfigPath = "";
        [Tooltip("Congestion control DROP: a late pose is dropped, never waited for (live VR)")]
        public bool dropWhenCongested = true;
        [Tooltip("Periodic wrenches per second asked for in the Join (0: the session's default, 250 Hz at 1 ms). " +
                 "Granted as a whole number of physics ticks, e.g. 90 -> every 11 ticks (90.9 Hz); at most 1 / dt (1000 Hz)")]
        public double wrenchRateHz = 0;

        [Header("Scene")]
        [Tooltip("The hand: an XR controller's Transform, or any Transform")]
        public Transform source;
        [Tooltip("The station frame's origin in this scene (none: world origin)")]
        public Transform stationOrigin;
        [Tooltip("Driven from SessionState: the payload's centre of mass")]
        public Transform payload;
        [Tooltip("Scaled along the felt force (-wrench): its local +z points along the force")]
        public Transform forceArrow;
        public float arrowMetresPerNewton = 0.002f;
        [Tooltip("Force (N) that maps to haptic amplitude 1")]
        public float hapticFullScaleN = 200f;

        /// <summary>Haptic amplitude 0..1 each frame (hook your controller's haptics here).</summary>
        public event Action<float> HapticAmplitude;
        /// <summary>Each server Error concerning this trainee (the message says what to fix).</summary>
        public event Action<ServerError> ServerErrorReceived;

        public CocarryClient Client { get; private set; }
        public WrenchSample LastWrench { get; private set; }
        public TraineeStatus Status { get; private set; }
        public string LastProblem { get; private set; }
        /// <summary>The periodic wrench rate (Hz) the Join granted (0 before an accepted Join).</summary>
        public double GrantedWrenchRateHz { get { return Client != null ? Client.GrantedWrenchRateHz : 0; } }

        void OnEnable()
        {
            try
            {
                var flags = dropWhenCongested ? ClientFlags.DropWhenCongested : ClientFlags.None;
                Client = new CocarryClient(session, trainee, connect, string.IsNullOrEmpty(zenohConfigPath) ? null : zenohConfigPath, flags);
                Client.WrenchRateHz = wrenchRateHz; // NaN or negative: throws, and the client is closed below
                string reason;
                if (!Client.TryJoin(out reason))
                {
                    LastProblem = reason;
                    Debug.LogWarning("cocarry: " + reason);
                }
            }
            catch (Exception e)
            {
                LastProblem = e.Message;
                Debug.LogError("cocarry: " + e.Message);
                if (Client != null) Client.Dispose();
                Client = null;
            }
        }

        void OnDisable()
        {
            if (Client != null) Client.Dispose();
            Client = null;
        }

        void Update()
        {
            if (Client == null || source == null) return;
            Vector3 p = source.position;
            Quaternion r = source.rotation;
            if (stationOrigin != null)
            {
                p = stationOrigin.InverseTransformPoint(p);
                r = Quaternion.Inverse(stationOrigin.rotation) * r;
            }
            try
            {
                // trackingValid: an XR source that lost tracking should keep its last good pose and pass false
                Client.PublishUnityPose(new Vec3d(p.x, p.y, p.z), new QuatXyzw(r.x, r.y, r.z, r.w), source.gameObject.activeInHierarchy);
            }
            catch (CocarryException e)
            {
                LastProblem = e.Message;
            }

            WrenchSample w;
            if (Client.TryGetWrench(out w))
            {
                LastWrench = w;
                Status = w.Status;
                Vec3d felt = Frames.ToUnity(-w.force); // the hand feels the reaction, -wrench
                var f = new Vector3((float)felt.x, (float)felt.y, (float)felt.z);
                if (forceArrow != null)
                {
                    forceArrow.position = source.position;
                    if (f.sqrMagnitude > 1e-6f) forceArrow.rotation = Quaternion.LookRotation(ToWorldDir(f));
                    forceArrow.localScale = new Vector3(1f, 1f, f.magnitude * arrowMetresPerNewton);
                }
                if (HapticAmplitude != null) HapticAmplitude(Mathf.Clamp01(f.magnitude / hapticFullScaleN));
            }

            PayloadState s;
            if (payload != null && Client.TryGetState(out s))
            {
                Vec3d u = Frames.ToUnity(s.payloadPosition);
                QuatXyzw q = Frames.ToUnity(s.payloadOrientation);
                Vector3 pos = new Vector3((float)u.x, (float)u.y, (float)u.z);
                Quaternion rot = new Quaternion((float)q.x, (float)q.y, (float)q.z, (float)q.w);
                if (stationOrigin != null)
                {
                    pos = stationOrigin.TransformPoint(pos);
                    rot = stationOrigin.rotation * rot;
                }
                payload.SetPositionAndRotation(pos, rot);
            }

            ServerError e2;
            while (Client.TryTakeError(out e2))
            {
                LastProblem = e2.ToString();
                if (ServerErrorReceived != null) ServerErrorReceived(e2);
                else Debug.LogWarning("cocarry: " + e2);
            }
        }

        Vector3 ToWorldDir(Vector3 stationUnityDir)
        {
            return stationOrigin != null ? stationOrigin.TransformDirection(stationUnityDir) : stationUnityDir;
        }
    }
}
#endif
