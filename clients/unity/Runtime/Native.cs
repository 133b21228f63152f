// P/Invoke declarations of the cocarry native library's C ABI (clients/native/include/cocarry.h).
// Plain C#, no UnityEngine types: this file compiles and runs outside Unity (tests use Mono).
// The struct layouts mirror the header field for field (LayoutKind.Sequential, natural alignment).
using System;
using System.Runtime.InteropServices;

namespace Cocarry
{
    /// <summary>Result of every native call (CocarryStatus in cocarry.h).</summary>
    public enum Status
    {
        Ok = 0,
        NoData = 1,
        InvalidArgument = 2,
        ConnectFailed = 3,
        Timeout = 4,
        Refused = 5,
        ProtocolError = 6,
        Closed = 7,
        ZenohError = 8,
        BufferTooSmall = 9,
        InternalError = 10,
    }

    /// <summary>Flags of <see cref="CocarryClient"/> (COCARRY_FLAG_* in cocarry.h).</summary>
    [Flags]
    public enum ClientFlags : uint
    {
        None = 0,
        /// <summary>Zenoh peer mode instead of client mode.</summary>
        PeerMode = 1,
        /// <summary>Publish poses with congestion control DROP: a live VR loop never waits on the network (SPEC §1).</summary>
        DropWhenCongested = 2,
        /// <summary>Do not re-join by itself when the server answers STALE_SEQUENCE.</summary>
        NoAutoRejoin = 4,
    }

    /// <summary>TraineeStatus of the protocol.</summary>
    public enum TraineeStatus
    {
        Unspecified = 0,
        Waiting = 1,
        Active = 2,
        Stale = 3,
        Released = 4,
    }

    /// <summary>ErrorCode of the protocol (SPEC §8).</summary>
    public enum ErrorCode
    {
        Unspecified = 0,
        NotFinite = 1,
        NonUnitQuaternion = 2,
        PoseJump = 3,
        StaleSequence = 4,
        UnknownSession = 5,
        UnknownTrainee = 6,
        WrongSchemaVersion = 7,
        Truncated = 8,
        Oversized = 9,
        RateLimited = 10,
        WrongRole = 11,
        BadCommand = 12,
        OutOfRange = 13,
        RotationJump = 14,
    }

    /// <summary>A double-precision 3-vector (CocarryVec3).</summary>
    [StructLayout(LayoutKind.Sequential)]
    public struct Vec3d
    {
        public double x, y, z;
        public Vec3d(double x, double y, double z) { this.x = x; this.y = y; this.z = z; }
        public double Magnitude { get { return Math.Sqrt(x * x + y * y + z * z); } }
        public static Vec3d operator +(Vec3d a, Vec3d b) { return new Vec3d(a.x + b.x, a.y + b.y, a.z + b.z); }
        public static Vec3d operator -(Vec3d a, Vec3d b) { return new Vec3d(a.x - b.x, a.y - b.y, a.z - b.z); }
        public static Vec3d operator -(Vec3d a) { return new Vec3d(-a.x, -a.y, -a.z); }
        public static Vec3d operator *(Vec3d a, double k) { return new Vec3d(a.x * k, a.y * k, a.z * k); }
        public override string ToString() { return string.Format("({0:R}, {1:R}, {2:R})", x, y, z); }
    }

    /// <summary>A station-frame quaternion, stored (w, x, y, z) (CocarryQuat).</summary>
    [StructLayout(LayoutKind.Sequential)]
    public struct QuatWxyz
    {
        public double w, x, y, z;
        public QuatWxyz(double w, double x, double y, double z) { this.w = w; this.x = x; this.y = y; this.z = z; }
        public static QuatWxyz Identity { get { return new QuatWxyz(1, 0, 0, 0); } }
        public override string ToString() { return string.Format("(w {0:R}, x {1:R}, y {2:R}, z {3:R})", w, x, y, z); }
    }

    /// <summary>A Unity quaternion, stored (x, y, z, w) as Unity does (CocarryUnityQuat).</summary>
    [StructLayout(LayoutKind.Sequential)]
    public struct QuatXyzw
    {
        public double x, y, z, w;
        public QuatXyzw(double x, double y, double z, double w) { this.x = x; this.y = y; this.z = z; this.w = w; }
        public static QuatXyzw Identity { get { return new QuatXyzw(0, 0, 0, 1); } }
        public override string ToString() { return string.Format("(x {0:R}, y {1:R}, z {2:R}, w {3:R})", x, y, z, w); }
    }

    /// <summary>A handle pose in the station frame (CocarryPose).</summary>
    [StructLayout(LayoutKind.Sequential)]
    public struct Pose
    {
        public Vec3d position;
        public QuatWxyz orientation;
        public int trackingValid;
    }

    /// <summary>The latest WrenchOut, station frame, at and in the trainee's proxy frame (CocarryWrench).</summary>
    [StructLayout(LayoutKind.Sequential)]
    public struct WrenchSample
    {
        public Vec3d force;
        public Vec3d torque;
        public ulong tick;
        public double simTime;
        public ulong answersSeq;
        public long answersClientTimeNs;
        public long serverTimeNs;
        /// <summary>SaturationBit mask: bits 0-5 = fx fy fz tx ty tz.</summary>
        public uint saturation;
        public int status;
        /// <summary>Seconds since it arrived.</summary>
        public double ageS;
        public ulong received;
        public TraineeStatus Status { get { return (TraineeStatus)status; } }
    }

    /// <summary>The latest SessionState: the payload and this trainee's entry (CocarryPayloadState).</summary>
    [StructLayout(LayoutKind.Sequential)]
    public struct PayloadState
    {
        public ulong tick;
        public double simTime;
        public long serverTimeNs;
        public int paused;
        public int recording;
        public Vec3d payloadPosition;
        public QuatWxyz payloadOrientation;
        public Vec3d payloadLinearVelocity;
        public Vec3d payloadAngularVelocity;
        public Vec3d teamForce;
        public Vec3d teamTorque;
        public uint traineeCount;
        public int hasSelf;
        public int selfStatus;
        public uint selfSaturation;
        public ulong selfLastSeq;
        public Vec3d selfProxyPosition;
        public QuatWxyz selfProxyOrientation;
        public double ageS;
        public ulong received;
    }

    /// <summary>One server Error (CocarryErrorInfo) with its message.</summary>
    [StructLayout(LayoutKind.Sequential)]
    internal struct ErrorInfo
    {
        public int code;
        public ulong count;
        public ulong messageLen;
    }

    /// <summary>Round trips pose -> first answering wrench, and counters (CocarryLatency).</summary>
    [StructLayout(LayoutKind.Sequential)]
    public struct LatencyFigures
    {
        public ulong count;
        public double lastMs, meanMs, p50Ms, p90Ms, p99Ms, maxMs;
        public ulong posesSent, wrenchesReceived, statesReceived, errorsReceived, undecodable, rejoins, lastSeq;
    }

    /// <summary>The raw C ABI. Use <see cref="CocarryClient"/> instead.</summary>
    public static class Native
    {
        /// <summary>libcocarry.so (Linux, Android), cocarry.dll (Windows), libcocarry.dylib (macOS).</summary>
        public const string Lib = "cocarry";

        [DllImport(Lib, EntryPoint = "cocarry_version")] public static extern IntPtr Version();
        [DllImport(Lib, EntryPoint = "cocarry_status_name")] public static extern IntPtr StatusName(Status status);
        [DllImport(Lib, EntryPoint = "cocarry_last_message")] public static extern Status LastMessage(byte[] buf, UIntPtr len, out UIntPtr needed);
        [DllImport(Lib, EntryPoint = "cocarry_open")] public static extern Status Open(byte[] session, byte[] trainee, byte[] connect, byte[] zenohConfig, uint flags, out IntPtr client);
        [DllImport(Lib, EntryPoint = "cocarry_close")] public static extern Status Close(IntPtr client);
        [DllImport(Lib, EntryPoint = "cocarry_join")] public static extern Status Join(IntPtr client, uint timeoutMs);
        [DllImport(Lib, EntryPoint = "cocarry_set_wrench_rate")] public static extern Status SetWrenchRate(IntPtr client, double hz);
        [DllImport(Lib, EntryPoint = "cocarry_granted_wrench_rate")] public static extern Status GrantedWrenchRate(IntPtr client, out double hz, out uint everyTicks);
        [DllImport(Lib, EntryPoint = "cocarry_config_toml")] public static extern Status ConfigToml(IntPtr client, byte[] buf, UIntPtr len);
        [DllImport(Lib, EntryPoint = "cocarry_discover")] public static extern Status Discover(IntPtr client, uint timeoutMs, byte[] buf, UIntPtr len, out uint count);
        [DllImport(Lib, EntryPoint = "cocarry_publish_pose")] public static extern Status PublishPose(IntPtr client, ref Pose pose, out ulong seq);
        [DllImport(Lib, EntryPoint = "cocarry_publish_pose_unchecked")] public static extern Status PublishPoseUnchecked(IntPtr client, ref Pose pose, out ulong seq);
        [DllImport(Lib, EntryPoint = "cocarry_latest_wrench")] public static extern Status LatestWrench(IntPtr client, out WrenchSample w);
        [DllImport(Lib, EntryPoint = "cocarry_wait_wrench")] public static extern Status WaitWrench(IntPtr client, ulong answeringSeq, uint timeoutMs, out WrenchSample w);
        [DllImport(Lib, EntryPoint = "cocarry_latest_state")] public static extern Status LatestState(IntPtr client, out PayloadState s);
        [DllImport(Lib, EntryPoint = "cocarry_take_error")] internal static extern Status TakeError(IntPtr client, out ErrorInfo e, byte[] buf, UIntPtr len);
        [DllImport(Lib, EntryPoint = "cocarry_latency")] public static extern Status Latency(IntPtr client, out LatencyFigures l);
        [DllImport(Lib, EntryPoint = "cocarry_reset_latency")] public static extern Status ResetLatency(IntPtr client);
        [DllImport(Lib, EntryPoint = "cocarry_unity_to_server_vector")] public static extern Status UnityToServerVector(ref Vec3d u, out Vec3d s);
        [DllImport(Lib, EntryPoint = "cocarry_server_to_unity_vector")] public static extern Status ServerToUnityVector(ref Vec3d s, out Vec3d u);
        [DllImport(Lib, EntryPoint = "cocarry_unity_to_server_pseudovector")] public static extern Status UnityToServerPseudovector(ref Vec3d u, out Vec3d s);
        [DllImport(Lib, EntryPoint = "cocarry_server_to_unity_pseudovector")] public static extern Status ServerToUnityPseudovector(ref Vec3d s, out Vec3d u);
        [DllImport(Lib, EntryPoint = "cocarry_unity_to_server_quaternion")] public static extern Status UnityToServerQuaternion(ref QuatXyzw u, out QuatWxyz s);
        [DllImport(Lib, EntryPoint = "cocarry_server_to_unity_quaternion")] public static extern Status ServerToUnityQuaternion(ref QuatWxyz s, out QuatXyzw u);

        /// <summary>The calling thread's last failure message (what happened and what to do).</summary>
        public static string LastMessageText()
        {
            var buf = new byte[1024];
            UIntPtr needed;
            if (LastMessage(buf, (UIntPtr)buf.Length, out needed) == Status.BufferTooSmall)
            {
                buf = new byte[(int)needed.ToUInt64()];
                LastMessage(buf, (UIntPtr)buf.Length, out needed);
            }
            return CString(buf);
        }

        public static string VersionText() { return Marshal.PtrToStringAnsi(Version()); }

        internal static byte[] Utf8(string s)
        {
            return s == null ? null : System.Text.Encoding.UTF8.GetBytes(s + "\0");
        }

        internal static string CString(byte[] buf)
        {
            int n = Array.IndexOf(buf, (byte)0);
            return System.Text.Encoding.UTF8.GetString(buf, 0, n < 0 ? buf.Length : n);
        }
    }
}
