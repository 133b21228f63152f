//! Unity <-> server (station) frame conversion, protocol/SPEC.md §10.
//!
//! Unity: left-handed, x right, y up, z forward, quaternions stored (x, y, z, w).
//! Server: right-handed, x forward, y left, z up, quaternions stored (w, x, y, z).
//! Vectors (positions, velocities, forces) map with `A`; pseudo-vectors (torques,
//! angular velocities) with `-A`; quaternions by a signed permutation. Every
//! mapping only permutes and negates, so it is exact both ways.

/// A 3-vector `[x, y, z]`.
pub type V3 = [f64; 3];

/// Unity vector (position, velocity, force) to the station frame: `s = A u = (u.z, -u.x, u.y)`.
pub fn unity_to_server_vector(u: V3) -> V3 {
    [u[2], -u[0], u[1]]
}

/// Station-frame vector to Unity: `u = Aᵀ s = (-s.y, s.z, s.x)`.
pub fn server_to_unity_vector(s: V3) -> V3 {
    [-s[1], s[2], s[0]]
}

/// Unity pseudo-vector (torque, angular velocity) to the station frame: `s = -A u = (-u.z, u.x, -u.y)`.
pub fn unity_to_server_pseudovector(u: V3) -> V3 {
    [-u[2], u[0], -u[1]]
}

/// Station-frame pseudo-vector to Unity: `u = -Aᵀ s = (s.y, -s.z, -s.x)`.
pub fn server_to_unity_pseudovector(s: V3) -> V3 {
    [s[1], -s[2], -s[0]]
}

/// Unity quaternion `(x, y, z, w)` to a station quaternion `(w, x, y, z) = (u.w, -u.z, u.x, -u.y)`.
pub fn unity_to_server_quaternion(u_xyzw: [f64; 4]) -> [f64; 4] {
    let [x, y, z, w] = u_xyzw;
    [w, -z, x, -y]
}

/// Station quaternion `(w, x, y, z)` to Unity `(x, y, z, w) = (s.y, -s.z, -s.x, s.w)`.
pub fn server_to_unity_quaternion(s_wxyz: [f64; 4]) -> [f64; 4] {
    let [w, x, y, z] = s_wxyz;
    [y, -z, -x, w]
}

/// Rotate `v` by the unit quaternion `(w, x, y, z)` (right-handed, the server's convention;
/// Unity's `Quaternion * Vector3` is the same formula on its own (x, y, z, w) numbers).
pub fn rotate(q_wxyz: [f64; 4], v: V3) -> V3 {
    let [w, x, y, z] = q_wxyz;
    let u = [x, y, z];
    let t = scale(cross(u, v), 2.0);
    let a = add(v, scale(t, w));
    add(a, cross(u, t))
}

/// Unity's `Quaternion * Vector3` on a Unity quaternion `(x, y, z, w)`.
pub fn unity_rotate(q_xyzw: [f64; 4], v: V3) -> V3 {
    let [x, y, z, w] = q_xyzw;
    rotate([w, x, y, z], v)
}

fn cross(a: V3, b: V3) -> V3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

fn scale(a: V3, k: f64) -> V3 {
    [a[0] * k, a[1] * k, a[2] * k]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &[f64], b: &[f64], tol: f64) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
    }

    /// The worked example of SPEC §10, parsed from the spec itself so the two cannot drift.
    fn worked_example() -> std::collections::HashMap<String, Vec<f64>> {
        let spec = include_str!("../../../protocol/SPEC.md");
        let begin = spec.find("<!-- worked-example:begin -->").expect("worked example in SPEC.md");
        let end = spec.find("<!-- worked-example:end -->").expect("worked example end");
        let mut out = std::collections::HashMap::new();
        for line in spec[begin..end].lines() {
            let Some((name, value)) = line.split_once('=') else { continue };
            let value = value.trim();
            if !(value.starts_with('(') && value.ends_with(')')) {
                continue;
            }
            let nums: Vec<f64> = value[1..value.len() - 1].split(',').map(|s| s.trim().parse().unwrap()).collect();
            out.insert(name.trim().to_string(), nums);
        }
        out
    }

    #[test]
    fn spec_worked_example_both_ways() {
        let ex = worked_example();
        let g = |k: &str| -> Vec<f64> { ex.get(k).unwrap_or_else(|| panic!("{k} in the worked example")).clone() };
        let v = |k: &str| -> V3 {
            let x = g(k);
            [x[0], x[1], x[2]]
        };
        let q4 = |k: &str| -> [f64; 4] {
            let x = g(k);
            [x[0], x[1], x[2], x[3]]
        };
        assert!(close(&unity_to_server_vector(v("unity.position")), &v("server.position"), 1e-12));
        assert!(close(&server_to_unity_vector(v("server.position")), &v("unity.position"), 1e-12));
        assert!(close(&unity_to_server_vector(v("unity.force")), &v("server.force"), 1e-12));
        assert!(close(&server_to_unity_vector(v("server.force")), &v("unity.force"), 1e-12));
        assert!(close(&unity_to_server_pseudovector(v("unity.torque")), &v("server.torque"), 1e-12));
        assert!(close(&server_to_unity_pseudovector(v("server.torque")), &v("unity.torque"), 1e-12));
        assert!(close(&unity_to_server_pseudovector(v("unity.angular_velocity")), &v("server.angular_velocity"), 1e-12));
        assert!(close(&server_to_unity_pseudovector(v("server.angular_velocity")), &v("unity.angular_velocity"), 1e-12));
        assert!(close(&unity_to_server_quaternion(q4("unity.rotation_xyzw")), &q4("server.quaternion_wxyz"), 1e-8));
        assert!(close(&server_to_unity_quaternion(q4("server.quaternion_wxyz")), &q4("unity.rotation_xyzw"), 1e-8));
    }

    struct Lcg(u64);
    impl Lcg {
        fn next(&mut self) -> f64 {
            self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((self.0 >> 11) as f64) / ((1u64 << 53) as f64) * 2.0 - 1.0
        }
        fn unit_quat(&mut self) -> [f64; 4] {
            loop {
                let q = [self.next(), self.next(), self.next(), self.next()];
                let n = q.iter().map(|x| x * x).sum::<f64>().sqrt();
                if n > 0.1 && n <= 1.0 {
                    return [q[0] / n, q[1] / n, q[2] / n, q[3] / n];
                }
            }
        }
        fn v3(&mut self) -> V3 {
            [self.next() * 3.0, self.next() * 3.0, self.next() * 3.0]
        }
    }

    #[test]
    fn random_rotations_both_ways() {
        let mut rng = Lcg(0x5eed);
        for _ in 0..2000 {
            let qu = rng.unit_quat();
            let v = rng.v3();
            let qs = unity_to_server_quaternion(qu);
            // the same physical rotation: rotating in Unity then converting == converting then rotating
            let lhs = unity_to_server_vector(unity_rotate(qu, v));
            let rhs = rotate(qs, unity_to_server_vector(v));
            assert!(close(&lhs, &rhs, 1e-9), "{qu:?} {v:?}: {lhs:?} != {rhs:?}");
            // exact round trips both ways
            assert_eq!(server_to_unity_quaternion(qs), qu);
            let qs2 = rng.unit_quat();
            assert_eq!(unity_to_server_quaternion(server_to_unity_quaternion(qs2)), qs2);
            assert_eq!(server_to_unity_vector(unity_to_server_vector(v)), v);
            assert_eq!(unity_to_server_pseudovector(server_to_unity_pseudovector(v)), v);
            // the server's rotation read back in Unity is the same rotation
            let back = server_to_unity_vector(rotate(qs2, unity_to_server_vector(v)));
            let unity_side = unity_rotate(server_to_unity_quaternion(qs2), v);
            assert!(close(&back, &unity_side, 1e-9));
            // power F·v + τ·ω is the same in both frames
            let (f, vel, tau, om) = (rng.v3(), rng.v3(), rng.v3(), rng.v3());
            let pu = dot(f, vel) + dot(tau, om);
            let ps = dot(unity_to_server_vector(f), unity_to_server_vector(vel))
                + dot(unity_to_server_pseudovector(tau), unity_to_server_pseudovector(om));
            assert!((pu - ps).abs() < 1e-9);
        }
    }

    fn dot(a: V3, b: V3) -> f64 {
        a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    }
}
