// Checks of the plain-C# part of the Unity package, run outside Unity (Mono) by
// tests/test_unity_csharp.py against the real native library and a real `cocarry serve`.
//
//   mono ClientCheck.exe frames <protocol/SPEC.md>     frame conversions: SPEC §10's worked example,
//                                                      random rotations both ways, C# == native library
//   mono ClientCheck.exe live <endpoint> <session>     two trainees join, publish Unity poses at 90 Hz,
//                                                      half-force then antagonism, a bad input's codes
//   mono ClientCheck.exe rate <endpoint> <session>     the negotiated wrench rate: refused locally (NaN,
//                                                      negative) and by the server (5000 Hz), 90 Hz granted,
//                                                      the periodic wrenches on the granted ticks
//
// Each mode prints exactly one JSON object on stdout (the Python test asserts on it) and exits 0;
// a failed check inside exits 1 with the reason on stderr.
using System;
using System.Collections.Generic;
using System.Globalization;
using System.IO;
using System.Text;
using System.Threading;
using Cocarry;

static class ClientCheck
{
    static int Main(string[] args)
    {
        Thread.CurrentThread.CurrentCulture = CultureInfo.InvariantCulture;
        try
        {
            if (args.Length >= 2 && args[0] == "frames") return FramesCheck(args[1]);
            if (args.Length >= 3 && args[0] == "live") return Live(args[1], args[2]);
            if (args.Length >= 3 && args[0] == "rate") return Rate(args[1], args[2]);
            Console.Error.WriteLine("usage: ClientCheck.exe frames SPEC.md | live ENDPOINT SESSION | rate ENDPOINT SESSION");
            return 2;
        }
        catch (Exception e)
        {
            Console.Error.WriteLine("check failed: " + e.Message);
            return 1;
        }
    }

    static void Require(bool ok, string what)
    {
        if (!ok) throw new Exception(what);
    }

    static bool Close(Vec3d a, Vec3d b, double tol)
    {
        return Math.Abs(a.x - b.x) <= tol && Math.Abs(a.y - b.y) <= tol && Math.Abs(a.z - b.z) <= tol;
    }

    static bool Close(QuatWxyz a, QuatWxyz b, double tol)
    {
        return Math.Abs(a.w - b.w) <= tol && Math.Abs(a.x - b.x) <= tol && Math.Abs(a.y - b.y) <= tol && Math.Abs(a.z - b.z) <= tol;
    }

    static bool Same(QuatXyzw a, QuatXyzw b)
    {
        return a.x == b.x && a.y == b.y && a.z == b.z && a.w == b.w;
    }

    static double[] Numbers(Dictionary<string, double[]> ex, string key)
    {
        double[] v;
        Require(ex.TryGetValue(key, out v), key + " missing from the worked example");
        return v;
    }

    static Vec3d V(Dictionary<string, double[]> ex, string key)
    {
        var v = Numbers(ex, key);
        return new Vec3d(v[0], v[1], v[2]);
    }

    static int FramesCheck(string specPath)
    {
        // the worked example, parsed from SPEC.md itself
        string spec = File.ReadAllText(specPath);
        int begin = spec.IndexOf("<!-- worked-example:begin -->");
        int end = spec.IndexOf("<!-- worked-example:end -->");
        Require(begin >= 0 && end > begin, "no worked example in " + specPath);
        var ex = new Dictionary<string, double[]>();
        foreach (var raw in spec.Substring(begin, end - begin).Split('\n'))
        {
            int eq = raw.IndexOf('=');
            if (eq < 0) continue;
            string value = raw.Substring(eq + 1).Trim();
            if (!value.StartsWith("(") || !value.EndsWith(")")) continue;
            var parts = value.Substring(1, value.Length - 2).Split(',');
            var nums = new double[parts.Length];
            for (int i = 0; i < parts.Length; i++) nums[i] = double.Parse(parts[i].Trim(), CultureInfo.InvariantCulture);
            ex[raw.Substring(0, eq).Trim()] = nums;
        }
        var qu = Numbers(ex, "unity.rotation_xyzw");
        var qs = Numbers(ex, "server.quaternion_wxyz");
        var uq = new QuatXyzw(qu[0], qu[1], qu[2], qu[3]);
        var sq = new QuatWxyz(qs[0], qs[1], qs[2], qs[3]);
        int exampleChecks = 0;
        Action<bool, string> check = (ok, what) => { Require(ok, "worked example: " + what); exampleChecks++; };
        check(Close(Frames.ToServer(V(ex, "unity.position")), V(ex, "server.position"), 1e-12), "position to server");
        check(Close(Frames.ToUnity(V(ex, "server.position")), V(ex, "unity.position"), 1e-12), "position to unity");
        check(Close(Frames.ToServer(V(ex, "unity.force")), V(ex, "server.force"), 1e-12), "force to server");
        check(Close(Frames.ToUnity(V(ex, "server.force")), V(ex, "unity.force"), 1e-12), "force to unity");
        check(Close(Frames.ToServerPseudo(V(ex, "unity.torque")), V(ex, "server.torque"), 1e-12), "torque to server");
        check(Close(Frames.ToUnityPseudo(V(ex, "server.torque")), V(ex, "unity.torque"), 1e-12), "torque to unity");
        check(Close(Frames.ToServerPseudo(V(ex, "unity.angular_velocity")), V(ex, "server.angular_velocity"), 1e-12), "angular velocity to server");
        check(Close(Frames.ToUnityPseudo(V(ex, "server.angular_velocity")), V(ex, "unity.angular_velocity"), 1e-12), "angular velocity to unity");
        check(Close(Frames.ToServer(uq), sq, 1e-8), "rotation to server");
        var back = Frames.ToUnity(sq);
        check(Math.Abs(back.x - uq.x) < 1e-8 && Math.Abs(back.y - uq.y) < 1e-8 && Math.Abs(back.z - uq.z) < 1e-8 && Math.Abs(back.w - uq.w) < 1e-8, "rotation to unity");

        // random rotations both ways, and the C# code against the native library's
        var rng = new Random(20261221);
        int n = 2000, nativeAgree = 0;
        double worst = 0;
        for (int i = 0; i < n; i++)
        {
            var q = RandomUnityQuat(rng);
            var v = new Vec3d(rng.NextDouble() * 6 - 3, rng.NextDouble() * 6 - 3, rng.NextDouble() * 6 - 3);
            var qsrv = Frames.ToServer(q);
            var lhs = Frames.ToServer(Frames.UnityRotate(q, v));
            var rhs = Frames.Rotate(qsrv, Frames.ToServer(v));
            worst = Math.Max(worst, (lhs - rhs).Magnitude);
            Require(Close(lhs, rhs, 1e-9), "a Unity rotation and its server quaternion turn a vector differently: " + q);
            Require(Same(Frames.ToUnity(qsrv), q), "quaternion round trip is not exact: " + q);
            var s2 = Frames.ToServer(RandomUnityQuat(rng));
            var viaUnity = Frames.ToUnity(Frames.Rotate(s2, Frames.ToServer(v)));
            Require(Close(viaUnity, Frames.UnityRotate(Frames.ToUnity(s2), v), 1e-9), "server rotation read back in Unity differs");
            Require(Close(Frames.ToUnity(Frames.ToServer(v)), v, 0) && Close(Frames.ToUnityPseudo(Frames.ToServerPseudo(v)), v, 0), "vector round trip is not exact");
            // power F·v + τ·ω is the same in both frames
            var f = new Vec3d(rng.NextDouble(), rng.NextDouble() - 0.5, rng.NextDouble() * 2);
            var tau = new Vec3d(rng.NextDouble() - 0.5, rng.NextDouble(), -rng.NextDouble());
            var om = new Vec3d(rng.NextDouble(), -rng.NextDouble(), rng.NextDouble() - 0.5);
            double pu = Frames.Dot(f, v) + Frames.Dot(tau, om);
            double ps = Frames.Dot(Frames.ToServer(f), Frames.ToServer(v)) + Frames.Dot(Frames.ToServerPseudo(tau), Frames.ToServerPseudo(om));
            Require(Math.Abs(pu - ps) < 1e-9, "power differs between frames");
            // the native library's conversions agree bit for bit
            Vec3d nv, np; QuatWxyz nq; QuatXyzw nu;
            Require(Native.UnityToServerVector(ref v, out nv) == Status.Ok, "native vector conversion failed");
            Require(Native.UnityToServerPseudovector(ref v, out np) == Status.Ok, "native pseudovector conversion failed");
            Require(Native.UnityToServerQuaternion(ref q, out nq) == Status.Ok, "native quaternion conversion failed");
            Require(Native.ServerToUnityQuaternion(ref qsrv, out nu) == Status.Ok, "native quaternion conversion failed");
            Require(Close(nv, Frames.ToServer(v), 0) && Close(np, Frames.ToServerPseudo(v), 0) && Close(nq, qsrv, 0) && Same(nu, q),
                    "the native library and the C# conversions differ at " + q + " " + v);
            nativeAgree++;
        }
        var o = new Json();
        o.Add("mode", "frames").Add("example_checks", exampleChecks).Add("random_rotations", n)
         .Add("native_agree", nativeAgree).Add("worst_rotation_error", worst).Add("library_version", CocarryClient.LibraryVersion);
        Console.WriteLine(o);
        return 0;
    }

    static QuatXyzw RandomUnityQuat(Random rng)
    {
        while (true)
        {
            double x = rng.NextDouble() * 2 - 1, y = rng.NextDouble() * 2 - 1, z = rng.NextDouble() * 2 - 1, w = rng.NextDouble() * 2 - 1;
            double n = Math.Sqrt(x * x + y * y + z * z + w * w);
            if (n > 0.1 && n <= 1) return new QuatXyzw(x / n, y / n, z / n, w / n);
        }
    }

    // ---- live ---------------------------------------------------------------------------------

    class Trainee
    {
        public CocarryClient Client;
        public Vec3d UnityStart;
        public Vec3d UnityOffset;
        public ulong LastSeq;
    }

    static void Step(Trainee[] ts)
    {
        foreach (var t in ts)
            t.LastSeq = t.Client.PublishUnityPose(t.UnityStart + t.UnityOffset, QuatXyzw.Identity);
    }

    /// <summary>Publish at ~90 Hz until `done` holds on `need` consecutive frames (or the deadline).</summary>
    static bool RunUntil(Trainee[] ts, Func<bool> done, double seconds, int need)
    {
        var sw = System.Diagnostics.Stopwatch.StartNew();
        int streak = 0;
        while (sw.Elapsed.TotalSeconds < seconds)
        {
            Step(ts);
            Thread.Sleep(11);
            streak = done() ? streak + 1 : 0;
            if (streak >= need) return true;
        }
        return false;
    }

    static WrenchSample Latest(Trainee t)
    {
        WrenchSample w;
        return t.Client.TryGetWrench(out w) ? w : new WrenchSample();
    }

    static int Live(string endpoint, string session)
    {
        var o = new Json();
        o.Add("mode", "live");

        // a trainee the config does not list: the Join is refused with the configured names
        using (var stranger = new CocarryClient(session, "nobody", endpoint))
        {
            try
            {
                stranger.Join(5000);
                o.Add("stranger_join", "accepted");
            }
            catch (CocarryException e)
            {
                o.Add("stranger_join", e.Status.ToString()).Add("stranger_reason", e.Message);
            }
        }
        try
        {
            new CocarryClient(session, "bad/name", endpoint).Dispose();
            o.Add("bad_name_status", "Ok");
        }
        catch (CocarryException e)
        {
            o.Add("bad_name_status", e.Status.ToString());
        }

        var t1 = new Trainee { Client = new CocarryClient(session, "trainee1", endpoint), UnityStart = new Vec3d(-0.2, 1.1, 0.4) };
        var t2 = new Trainee { Client = new CocarryClient(session, "trainee2", endpoint), UnityStart = new Vec3d(0.2, 1.1, 0.4) };
        var both = new[] { t1, t2 };
        try
        {
            t1.Client.Join(5000);
            t2.Client.Join(5000);
            o.Add("joined", true).Add("config_has_trainee2", (t1.Client.ConfigToml ?? "").Contains("trainee2"));
            o.Add("servers", string.Join(",", t1.Client.Discover(2000)));

            // K = M / (2 dt1 dt2) from the config the Join returned
            double mass = TomlNumber(t1.Client.ConfigToml, "[payload]", "mass");
            double dt1 = TomlNumber(t1.Client.ConfigToml, "[sensor]", "dt1");
            double dt2 = TomlNumber(t1.Client.ConfigToml, "[sensor]", "dt2");
            double k = mass / (2 * dt1 * dt2);
            o.Add("stiffness_n_per_m", k);

            // grab: both hold still until both are ACTIVE and answered
            bool grabbed = RunUntil(both, () => Latest(t1).Status == TraineeStatus.Active && Latest(t2).Status == TraineeStatus.Active, 20, 5);
            o.Add("grabbed", grabbed);

            // half force: trainee 1 pulls its hand 0.1 m along the server's -x (Unity -z); the payload
            // settles halfway, so each sensor sees K * 0.1 / 2, in opposite directions
            double d = 0.1;
            t1.UnityOffset = Frames.ToUnity(new Vec3d(-d, 0, 0));
            double expect = k * d / 2;
            // settled: both forces in the band and the payload at rest, for half a second
            Func<bool> settledHalf = () =>
            {
                var a = Latest(t1); var b = Latest(t2);
                PayloadState ps;
                bool still = t1.Client.TryGetState(out ps) && ps.payloadLinearVelocity.Magnitude < 0.005;
                return still && Math.Abs(a.force.x + expect) < 0.1 * expect && Math.Abs(b.force.x - expect) < 0.1 * expect;
            };
            var settleWatch = System.Diagnostics.Stopwatch.StartNew();
            bool half = RunUntil(both, settledHalf, 40, 45);
            o.Add("half_settle_s", settleWatch.Elapsed.TotalSeconds);
            var w1 = Latest(t1); var w2 = Latest(t2);
            PayloadState st;
            t1.Client.TryGetState(out st);
            o.Add("half_settled", half).Add("half_expected_n", expect)
             .Add("half_t1_fx", w1.force.x).Add("half_t2_fx", w2.force.x)
             .Add("half_t1_unity_fz", Frames.ToUnity(w1.force).z)
             .Add("half_t1_sat", w1.saturation).Add("half_t2_sat", w2.saturation)
             .Add("half_payload_x", st.payloadPosition.x).Add("half_payload_speed", st.payloadLinearVelocity.Magnitude).Add("state_has_self", st.hasSelf).Add("state_trainees", st.traineeCount);

            // antagonism: trainee 1 pulls 0.3 m; trainee 2 (limit 200 N) saturates
            t1.UnityOffset = Frames.ToUnity(new Vec3d(-0.3, 0, 0));
            bool sat = RunUntil(both, () => (Latest(t2).saturation & 1) != 0, 30, 5);
            w1 = Latest(t1); w2 = Latest(t2);
            o.Add("antagonism_saturated", sat).Add("anta_t1_fx", w1.force.x).Add("anta_t2_fx", w2.force.x)
             .Add("anta_t1_sat", w1.saturation).Add("anta_t2_sat", w2.saturation);

            // latency over a steady second at 90 Hz
            t1.Client.ResetLatency();
            RunUntil(both, () => false, 1.0, 1);
            var lat = t1.Client.Latency;
            o.Add("latency_count", lat.count).Add("latency_p50_ms", lat.p50Ms).Add("latency_p99_ms", lat.p99Ms).Add("latency_max_ms", lat.maxMs);

            // a bad input: the local check refuses it (not sent); sent unchecked, the server answers code 2
            t1.Client.TakeErrors();
            var badQ = new QuatWxyz(0.5, 0, 0, 0);
            try
            {
                t1.Client.PublishPose(Frames.ToServer(t1.UnityStart), badQ);
                o.Add("local_check", "sent");
            }
            catch (CocarryException e)
            {
                o.Add("local_check", e.Status.ToString()).Add("local_check_message", e.Message);
            }
            t1.Client.PublishPoseUnchecked(Frames.ToServer(t1.UnityStart + t1.UnityOffset), badQ);
            ServerError got = new ServerError();
            bool gotError = false;
            var sw = System.Diagnostics.Stopwatch.StartNew();
            while (!gotError && sw.Elapsed.TotalSeconds < 10)
            {
                ServerError e;
                while (t1.Client.TryTakeError(out e))
                    if (e.Code == ErrorCode.NonUnitQuaternion) { got = e; gotError = true; }
                Thread.Sleep(10);
            }
            ServerError none;
            o.Add("server_error_code", gotError ? (int)got.Code : -1).Add("server_error_message", got.Message ?? "")
             .Add("server_error_count", got.Count).Add("errors_cleared", !t1.Client.TryTakeError(out none));
            var figures = t1.Client.Latency;
            o.Add("t1_poses_sent", figures.posesSent).Add("t1_wrenches", figures.wrenchesReceived).Add("t1_rejoins", figures.rejoins);
        }
        finally
        {
            t1.Client.Dispose();
            t2.Client.Dispose();
        }
        bool disposedThrows = false;
        try { t1.Client.Latency.ToString(); } catch (ObjectDisposedException) { disposedThrows = true; }
        o.Add("disposed_throws", disposedThrows);
        Console.WriteLine(o);
        return 0;
    }

    // ---- rate ---------------------------------------------------------------------------------

    static string Refusal(Action a)
    {
        try { a(); return "Ok"; }
        catch (CocarryException e) { return e.Status + ": " + e.Message; }
    }

    static int Rate(string endpoint, string session)
    {
        var o = new Json();
        o.Add("mode", "rate");
        using (var c = new CocarryClient(session, "trainee1", endpoint))
        {
            double hz0; uint ticks0;
            o.Add("granted_before_join", c.TryGetGrantedWrenchRate(out hz0, out ticks0)).Add("ticks_before_join", c.GrantedWrenchEveryTicks);
            // refused by the client, nothing sent and nothing changed
            o.Add("nan", Refusal(() => c.WrenchRateHz = double.NaN)).Add("negative", Refusal(() => c.WrenchRateHz = -1));
            o.Add("infinite", Refusal(() => c.WrenchRateHz = double.PositiveInfinity));
            o.Add("rate_after_refusals", c.WrenchRateHz);
            // refused by the server: above 1 / dt
            c.WrenchRateHz = 5000;
            o.Add("too_fast", Refusal(() => c.Join(5000))).Add("ticks_after_refused_join", c.GrantedWrenchEveryTicks);
            // 90 Hz: the nearest whole number of ticks
            c.WrenchRateHz = 90;
            c.Join(5000);
            o.Add("dt", TomlNumber(c.ConfigToml, "", "dt")).Add("asked_hz", c.WrenchRateHz);
            uint every = c.GrantedWrenchEveryTicks;
            o.Add("granted_every_ticks", every).Add("granted_hz", c.GrantedWrenchRateHz);
            Require(every > 0, "an accepted Join grants a period");

            // poses at ~30 Hz, the newest wrench polled about every millisecond. A wrench that answers the
            // same seq as the one seen before it is not a prompt answer (those answer a new seq): periodic.
            ulong first = c.PublishPose(new Vec3d(0, 0, 1), QuatWxyz.Identity);
            var sw = System.Diagnostics.Stopwatch.StartNew();
            double nextPose = 0.033;
            bool havePrev = false;
            ulong prevTick = 0, prevSeq = 0;
            long samples = 0, periodic = 0, offGrid = 0;
            var offTicks = new List<string>();
            var someTicks = new List<string>();
            while (periodic < 30 && sw.Elapsed.TotalSeconds < 20)
            {
                if (sw.Elapsed.TotalSeconds >= nextPose)
                {
                    c.PublishPose(new Vec3d(0, 0, 1), QuatWxyz.Identity);
                    nextPose += 0.033;
                }
                WrenchSample w;
                if (c.TryGetWrench(out w) && w.answersSeq >= first && (!havePrev || w.tick != prevTick))
                {
                    samples++;
                    if (havePrev && w.answersSeq == prevSeq)
                    {
                        periodic++;
                        if (someTicks.Count < 12) someTicks.Add(w.tick.ToString(CultureInfo.InvariantCulture));
                        if (w.tick % every != 0)
                        {
                            offGrid++;
                            if (offTicks.Count < 20) offTicks.Add(w.tick.ToString(CultureInfo.InvariantCulture));
                        }
                    }
                    havePrev = true;
                    prevTick = w.tick;
                    prevSeq = w.answersSeq;
                }
                Thread.Sleep(1);
            }
            o.Add("wrenches_seen", samples).Add("periodic", periodic).Add("periodic_off_grid", offGrid)
             .Add("off_grid_ticks", string.Join(",", offTicks)).Add("periodic_ticks", string.Join(",", someTicks));
        }
        Console.WriteLine(o);
        return 0;
    }

    /// <summary>A number `key = value` in a TOML table, "" = before the first table (enough for the session
    /// config's dt, [payload] and [sensor]).</summary>
    static double TomlNumber(string toml, string table, string key)
    {
        Require(toml != null, "no config from the Join");
        bool inTable = table == "";
        foreach (var raw in toml.Split('\n'))
        {
            var line = raw.Trim();
            if (line.StartsWith("[")) { inTable = line == table; continue; }
            if (!inTable) continue;
            int eq = line.IndexOf('=');
            if (eq > 0 && line.Substring(0, eq).Trim() == key)
                return double.Parse(line.Substring(eq + 1).Split('#')[0].Trim(), CultureInfo.InvariantCulture);
        }
        throw new Exception(key + " not in " + table + " of the session config");
    }

    /// <summary>A flat JSON object writer.</summary>
    class Json
    {
        readonly StringBuilder sb = new StringBuilder("{");
        bool first = true;
        Json Key(string k)
        {
            if (!first) sb.Append(", ");
            first = false;
            sb.Append('"').Append(k).Append("\": ");
            return this;
        }
        public Json Add(string k, string v) { Key(k); sb.Append('"').Append(Escape(v)).Append('"'); return this; }
        public Json Add(string k, bool v) { Key(k); sb.Append(v ? "true" : "false"); return this; }
        public Json Add(string k, long v) { Key(k); sb.Append(v.ToString(CultureInfo.InvariantCulture)); return this; }
        public Json Add(string k, ulong v) { Key(k); sb.Append(v.ToString(CultureInfo.InvariantCulture)); return this; }
        public Json Add(string k, double v)
        {
            Key(k);
            sb.Append(double.IsNaN(v) || double.IsInfinity(v) ? "null" : v.ToString("R", CultureInfo.InvariantCulture));
            return this;
        }
        static string Escape(string s)
        {
            var o = new StringBuilder();
            foreach (char c in s)
            {
                if (c == '"' || c == '\\') o.Append('\\').Append(c);
                else if (c < 0x20) o.AppendFormat("\\u{0:x4}", (int)c);
                else o.Append(c);
            }
            return o.ToString();
        }
        public override string ToString() { return sb.ToString() + "}"; }
    }
}
