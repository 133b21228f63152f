// Unity <-> server (station) frame conversion, protocol/SPEC.md §10. Plain C#, doubles.
// Unity: left-handed, x right, y up, z forward, quaternion (x, y, z, w).
// Server: right-handed, x forward, y left, z up, quaternion (w, x, y, z).
// Only signs and order change, so every conversion is exact both ways.
using System;

namespace Cocarry
{
    public static class Frames
    {
        /// <summary>Unity vector (position, velocity, force) to the station frame: s = A u = (u.z, -u.x, u.y).</summary>
        public static Vec3d ToServer(Vec3d u) { return new Vec3d(u.z, -u.x, u.y); }

        /// <summary>Station vector to Unity: u = Aᵀ s = (-s.y, s.z, s.x).</summary>
        public static Vec3d ToUnity(Vec3d s) { return new Vec3d(-s.y, s.z, s.x); }

        /// <summary>Unity pseudo-vector (torque, angular velocity) to the station frame: s = -A u = (-u.z, u.x, -u.y).</summary>
        public static Vec3d ToServerPseudo(Vec3d u) { return new Vec3d(-u.z, u.x, -u.y); }

        /// <summary>Station pseudo-vector to Unity: u = -Aᵀ s = (s.y, -s.z, -s.x).</summary>
        public static Vec3d ToUnityPseudo(Vec3d s) { return new Vec3d(s.y, -s.z, -s.x); }

        /// <summary>Unity rotation (x, y, z, w) to a station quaternion (w, x, y, z) = (u.w, -u.z, u.x, -u.y).</summary>
        public static QuatWxyz ToServer(QuatXyzw u) { return new QuatWxyz(u.w, -u.z, u.x, -u.y); }

        /// <summary>Station quaternion to a Unity rotation (x, y, z, w) = (s.y, -s.z, -s.x, s.w).</summary>
        public static QuatXyzw ToUnity(QuatWxyz s) { return new QuatXyzw(s.y, -s.z, -s.x, s.w); }

        /// <summary>Rotate v by a station quaternion (right-handed).</summary>
        public static Vec3d Rotate(QuatWxyz q, Vec3d v)
        {
            // v' = v + 2w (u x v) + 2 u x (u x v), u = (x, y, z)
            var u = new Vec3d(q.x, q.y, q.z);
            var t = Cross(u, v) * 2.0;
            return v + t * q.w + Cross(u, t);
        }

        /// <summary>Unity's Quaternion * Vector3: the same formula on Unity's own (x, y, z, w).</summary>
        public static Vec3d UnityRotate(QuatXyzw q, Vec3d v) { return Rotate(new QuatWxyz(q.w, q.x, q.y, q.z), v); }

        public static Vec3d Cross(Vec3d a, Vec3d b)
        {
            return new Vec3d(a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x);
        }

        public static double Dot(Vec3d a, Vec3d b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
    }
}
