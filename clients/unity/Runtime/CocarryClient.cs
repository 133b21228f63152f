// CocarryClient: one trainee's connection to a cocarry session, over the native library.
// Plain C# (no UnityEngine): it runs in Unity, in a .NET console program and under Mono.
// Threading: nothing is called back. Zenoh's threads inside the native library only store the
// latest wrench, state and errors; call TryGetWrench / TryGetState / TryTakeError from your own
// thread (Unity's main thread, once a frame). Calls on one client are not meant to run on two
// threads at once.
using System;
using System.Collections.Generic;

namespace Cocarry
{
    /// <summary>A native call failed: <see cref="Status"/> and the library's message (what to do).</summary>
    public class CocarryException : Exception
    {
        public Status Status { get; private set; }
        public CocarryException(Status status, string message) : base(message) { Status = status; }
    }

    /// <summary>A server Error (SPEC §8) concerning this trainee or the whole session.</summary>
    public struct ServerError
    {
        public ErrorCode Code;
        public ulong Count;
        public string Message;
        public override string ToString() { return string.Format("{0} (x{1}): {2}", Code, Count, Message); }
    }

    /// <summary>One trainee of one cocarry session (SPEC §7): open, Join, publish poses, poll wrenches.</summary>
    public sealed class CocarryClient : IDisposable
    {
        IntPtr handle;
        public string Session { get; private set; }
        public string Trainee { get; private set; }

        /// <summary>Open the Zenoh session and declare the subscribers, the pose publisher and the
        /// presence token.</summary>
        /// <param name="connect">Comma-separated Zenoh endpoints; null: the config's, or tcp/127.0.0.1:7447.</param>
        /// <param name="zenohConfig">Null, a JSON5 file path, or JSON5 text starting with '{'
        /// (the trainee's client config of `cocarry security init`: usrpwd, TLS, mTLS).</param>
        public CocarryClient(string session, string trainee, string connect = null, string zenohConfig = null,
                             ClientFlags flags = ClientFlags.None)
        {
            Session = session;
            Trainee = trainee;
            IntPtr h;
            Check(Native.Open(Native.Utf8(session), Native.Utf8(trainee), Native.Utf8(connect), Native.Utf8(zenohConfig), (uint)flags, out h));
            handle = h;
        }

        /// <summary>The native library's version.</summary>
        public static string LibraryVersion { get { return Native.VersionText(); } }

        IntPtr H
        {
            get
            {
                if (handle == IntPtr.Zero) throw new ObjectDisposedException("CocarryClient", "the client is closed");
                return handle;
            }
        }

        static void Check(Status s)
        {
            if (s != Status.Ok) throw new CocarryException(s, Native.LastMessageText());
        }

        double wrenchRateHz;

        /// <summary>Periodic WrenchOuts per second the next Join asks for (and every automatic re-join),
        /// besides the prompt answer to each accepted pose. 0 (default): the session's default
        /// (runtime.wrench_every_ticks, 250 Hz at dt = 1 ms). The server grants the nearest whole number of
        /// ticks within [1 / (1000 dt), 1 / dt] Hz (1..1000 Hz at 1 ms) and refuses a Join outside it
        /// (Status.Refused, the message names the bound). Setting NaN, infinity or a negative rate throws
        /// CocarryException(Status.InvalidArgument) and changes nothing. Set it before Join.</summary>
        public double WrenchRateHz
        {
            get { return wrenchRateHz; }
            set
            {
                Check(Native.SetWrenchRate(H, value));
                wrenchRateHz = value;
            }
        }

        /// <summary>The periodic WrenchOut rate (Hz) the latest accepted Join granted; 0 before one.</summary>
        public double GrantedWrenchRateHz
        {
            get
            {
                double hz; uint ticks;
                return TryGetGrantedWrenchRate(out hz, out ticks) ? hz : 0;
            }
        }

        /// <summary>The period (ticks) the latest accepted Join granted: a WrenchOut on every tick that is a
        /// multiple of it, besides the prompt answers; 0 before an accepted Join.</summary>
        public uint GrantedWrenchEveryTicks
        {
            get
            {
                double hz; uint ticks;
                return TryGetGrantedWrenchRate(out hz, out ticks) ? ticks : 0;
            }
        }

        /// <summary>The rate and period the latest accepted Join granted; false before one.</summary>
        public bool TryGetGrantedWrenchRate(out double hz, out uint everyTicks)
        {
            hz = 0;
            everyTicks = 0;
            var s = Native.GrantedWrenchRate(H, out hz, out everyTicks);
            if (s == Status.NoData) return false;
            Check(s);
            return true;
        }

        /// <summary>Send a Join and wait for the reply (blocking: call it once at start, not every frame).
        /// Throws CocarryException with Status.Refused and the server's reason when refused.</summary>
        public void Join(int timeoutMs = 2000) { Check(Native.Join(H, (uint)timeoutMs)); }

        /// <summary>Join; false with the reason when refused or when no server answered.</summary>
        public bool TryJoin(out string reason, int timeoutMs = 2000)
        {
            var s = Native.Join(H, (uint)timeoutMs);
            reason = s == Status.Ok ? "" : Native.LastMessageText();
            return s == Status.Ok;
        }

        /// <summary>The running session config (TOML) of the latest accepted Join, or null.</summary>
        public string ConfigToml
        {
            get
            {
                var buf = new byte[1 << 16];
                var s = Native.ConfigToml(H, buf, (UIntPtr)buf.Length);
                if (s == Status.NoData) return null;
                Check(s);
                return Native.CString(buf);
            }
        }

        /// <summary>Ids of the servers that own this session (empty when none answers in time).</summary>
        public string[] Discover(int timeoutMs = 1000)
        {
            var buf = new byte[4096];
            uint count;
            var s = Native.Discover(H, (uint)timeoutMs, buf, (UIntPtr)buf.Length, out count);
            if (s == Status.NoData) return new string[0];
            Check(s);
            return Native.CString(buf).Split('\n');
        }

        /// <summary>Publish a station-frame pose; returns its seq. Checked locally first: a pose the server
        /// would reject throws Status.InvalidArgument (the message names the ErrorCode) and is not sent.</summary>
        public ulong PublishPose(Vec3d position, QuatWxyz orientation, bool trackingValid = true)
        {
            var p = new Pose { position = position, orientation = orientation, trackingValid = trackingValid ? 1 : 0 };
            ulong seq;
            Check(Native.PublishPose(H, ref p, out seq));
            return seq;
        }

        /// <summary>Publish a pose given in Unity axes (position, rotation x y z w): converted (SPEC §10), then sent.</summary>
        public ulong PublishUnityPose(Vec3d unityPosition, QuatXyzw unityRotation, bool trackingValid = true)
        {
            return PublishPose(Frames.ToServer(unityPosition), Frames.ToServer(unityRotation), trackingValid);
        }

        /// <summary>Publish without the local checks (the server judges it): for tests of its rejections.</summary>
        public ulong PublishPoseUnchecked(Vec3d position, QuatWxyz orientation, bool trackingValid = true)
        {
            var p = new Pose { position = position, orientation = orientation, trackingValid = trackingValid ? 1 : 0 };
            ulong seq;
            Check(Native.PublishPoseUnchecked(H, ref p, out seq));
            return seq;
        }

        /// <summary>The newest wrench (station frame), non-blocking; false before the first.</summary>
        public bool TryGetWrench(out WrenchSample wrench)
        {
            var s = Native.LatestWrench(H, out wrench);
            if (s == Status.NoData) return false;
            Check(s);
            return true;
        }

        /// <summary>Block up to timeoutMs for a wrench answering seq or later (scripts and tests only).</summary>
        public WrenchSample WaitWrench(ulong answeringSeq, int timeoutMs)
        {
            WrenchSample w;
            Check(Native.WaitWrench(H, answeringSeq, (uint)timeoutMs, out w));
            return w;
        }

        /// <summary>The newest session state (payload pose, this trainee's entry), non-blocking.</summary>
        public bool TryGetState(out PayloadState state)
        {
            var s = Native.LatestState(H, out state);
            if (s == Status.NoData) return false;
            Check(s);
            return true;
        }

        /// <summary>Read and clear the oldest server Error not read yet; false when there is none.</summary>
        public bool TryTakeError(out ServerError error)
        {
            var buf = new byte[2048];
            ErrorInfo info;
            var s = Native.TakeError(H, out info, buf, (UIntPtr)buf.Length);
            error = new ServerError();
            if (s == Status.NoData) return false;
            if (s != Status.BufferTooSmall) Check(s);
            error.Code = (ErrorCode)info.code;
            error.Count = info.count;
            error.Message = Native.CString(buf);
            return true;
        }

        /// <summary>All unread server Errors (read and cleared).</summary>
        public List<ServerError> TakeErrors()
        {
            var list = new List<ServerError>();
            ServerError e;
            while (TryTakeError(out e)) list.Add(e);
            return list;
        }

        /// <summary>Round trips pose -> first answering wrench (this client's clock), and counters.</summary>
        public LatencyFigures Latency
        {
            get
            {
                LatencyFigures l;
                Check(Native.Latency(H, out l));
                return l;
            }
        }

        /// <summary>Forget the round trips so far (after a warm-up).</summary>
        public void ResetLatency() { Check(Native.ResetLatency(H)); }

        /// <summary>Drop the presence token (the server releases the trainee) and close the session.</summary>
        public void Dispose()
        {
            var h = handle;
            handle = IntPtr.Zero;
            if (h != IntPtr.Zero) Native.Close(h);
            GC.SuppressFinalize(this);
        }

        ~CocarryClient()
        {
            var h = handle;
            handle = IntPtr.Zero;
            if (h != IntPtr.Zero) Native.Close(h);
        }
    }
}
