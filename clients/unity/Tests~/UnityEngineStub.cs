// A stand-in for the few UnityEngine types CocarryHandle uses, so that tests/test_unity_csharp.py
// can compile the MonoBehaviour with Mono's mcs (with -define:UNITY_5_3_OR_NEWER) where no Unity
// editor exists. It checks that CocarryHandle compiles against this API surface, not Unity's
// behaviour; never ship it.
using System;

namespace UnityEngine
{
    public class Object { }
    public class Component : Object { public GameObject gameObject = new GameObject(); public Transform transform; }
    public class Behaviour : Component { public bool enabled = true; }
    public class MonoBehaviour : Behaviour { }
    public class GameObject : Object { public bool activeInHierarchy = true; }
    public struct Vector3
    {
        public float x, y, z;
        public Vector3(float x, float y, float z) { this.x = x; this.y = y; this.z = z; }
        public float sqrMagnitude { get { return x * x + y * y + z * z; } }
        public float magnitude { get { return (float)Math.Sqrt(sqrMagnitude); } }
    }
    public struct Quaternion
    {
        public float x, y, z, w;
        public Quaternion(float x, float y, float z, float w) { this.x = x; this.y = y; this.z = z; this.w = w; }
        public static Quaternion Inverse(Quaternion q) { return new Quaternion(-q.x, -q.y, -q.z, q.w); }
        public static Quaternion LookRotation(Vector3 forward) { return new Quaternion(0, 0, 0, 1); }
        public static Quaternion operator *(Quaternion a, Quaternion b) { return a; }
    }
    public class Transform : Component
    {
        public Vector3 position;
        public Quaternion rotation;
        public Vector3 localScale;
        public Vector3 InverseTransformPoint(Vector3 p) { return p; }
        public Vector3 TransformPoint(Vector3 p) { return p; }
        public Vector3 TransformDirection(Vector3 d) { return d; }
        public void SetPositionAndRotation(Vector3 p, Quaternion r) { position = p; rotation = r; }
    }
    public static class Debug
    {
        public static void Log(object m) { Console.Error.WriteLine(m); }
        public static void LogWarning(object m) { Console.Error.WriteLine(m); }
        public static void LogError(object m) { Console.Error.WriteLine(m); }
    }
    public static class Mathf { public static float Clamp01(float v) { return v < 0 ? 0 : v > 1 ? 1 : v; } }
    public class HeaderAttribute : Attribute { public HeaderAttribute(string h) { } }
    public class TooltipAttribute : Attribute { public TooltipAttribute(string t) { } }
    public class AddComponentMenu : Attribute { public AddComponentMenu(string m) { } }
}
