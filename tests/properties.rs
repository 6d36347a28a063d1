//! Property tests (proptest) of the geometry and the metrics on random inputs: Umeyama recovers
//! a random similarity from noiseless points, similarities and poses compose and invert to the
//! identity, and LDLJ is invariant to what the paper says it is invariant to (rigid motion of the
//! world and of the camera, the scale of positions, the speed of replay).

mod common;

use nalgebra::{Isometry3, Point3, UnitQuaternion, Vector3};
use proptest::prelude::*;
use raul::config::MetricsOptions;
use raul::geometry::pose::CameraToWorld;
use raul::geometry::sim3::{umeyama, Sim3};
use raul::metrics::compute_metrics;
use raul::trajectory::Trajectory;

/// `cases` random cases; a failing case is printed (minimal input), not written to a file.
fn config(cases: u32) -> ProptestConfig {
    ProptestConfig {
        cases,
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

fn rotation() -> impl Strategy<Value = UnitQuaternion<f64>> {
    (-3.1f64..3.1, -1.5f64..1.5, -3.1f64..3.1)
        .prop_map(|(r, p, y)| UnitQuaternion::from_euler_angles(r, p, y))
}

fn vector(extent: f64) -> impl Strategy<Value = Vector3<f64>> {
    (-extent..extent, -extent..extent, -extent..extent).prop_map(|(x, y, z)| Vector3::new(x, y, z))
}

fn similarity() -> impl Strategy<Value = Sim3> {
    (0.05f64..20.0, rotation(), vector(200.0)).prop_map(|(scale, rotation, translation)| Sim3 {
        scale,
        rotation,
        translation,
    })
}

fn close(a: &Sim3, b: &Sim3, tol: f64) -> bool {
    (a.scale - b.scale).abs() <= tol * b.scale
        && a.rotation.angle_to(&b.rotation) <= tol
        && (a.translation - b.translation).norm() <= tol * (1.0 + b.translation.norm())
}

proptest! {
    #![proptest_config(config(200))]

    #[test]
    fn umeyama_recovers_a_random_similarity_from_noiseless_points(
        truth in similarity(),
        points in prop::collection::vec(vector(50.0), 4..40),
    ) {
        let src: Vec<Point3<f64>> = points.iter().map(|v| Point3::from(*v)).collect();
        // Points nearly on a line leave the rotation about it undetermined.
        let c = src.iter().map(|p| p.coords).sum::<Vector3<f64>>() / src.len() as f64;
        let cov = src.iter().fold(nalgebra::Matrix3::zeros(), |m, p| {
            let d = p.coords - c;
            m + d * d.transpose()
        });
        let eig = cov.symmetric_eigen().eigenvalues;
        let (lo, hi) = (eig.min(), eig.max());
        prop_assume!(lo > 1e-3 * hi && hi > 1e-6);
        let dst: Vec<Point3<f64>> = src.iter().map(|p| truth.apply(p)).collect();
        let est = umeyama(&src, &dst, true).expect("a similarity");
        prop_assert!(close(&est, &truth, 1e-7), "estimated {est:?} vs {truth:?}");
    }

    #[test]
    fn a_similarity_composed_with_its_inverse_is_the_identity(s in similarity(), p in vector(100.0)) {
        let p = Point3::from(p);
        for id in [s.compose(&s.inverse()), s.inverse().compose(&s)] {
            prop_assert!(close(&id, &Sim3::identity(), 1e-9), "{id:?}");
            prop_assert!((id.apply(&p) - p).norm() < 1e-9 * (1.0 + p.coords.norm()) * s.scale.max(1.0 / s.scale));
        }
    }

    #[test]
    fn composition_applies_the_right_one_first(a in similarity(), b in similarity(), p in vector(100.0)) {
        let p = Point3::from(p);
        let direct = a.apply(&b.apply(&p));
        let composed = a.compose(&b).apply(&p);
        prop_assert!((direct - composed).norm() < 1e-9 * (1.0 + direct.coords.norm()));
    }

    #[test]
    fn a_pose_inverted_twice_is_itself_and_maps_its_centre_to_the_origin(
        q in rotation(),
        c in vector(100.0),
        s in similarity(),
    ) {
        let c2w = CameraToWorld::from_center_rotation(Point3::from(c), q);
        let w2c = c2w.inverse();
        let back = w2c.inverse();
        prop_assert!((back.center() - c2w.center()).norm() < 1e-9 * (1.0 + c.norm()));
        prop_assert!(back.rotation().angle_to(&q) < 1e-9);
        prop_assert!(w2c.to_camera(&c2w.center()).coords.norm() < 1e-9 * (1.0 + c.norm()));
        // COLMAP's (qvec, tvec) round trip.
        let (qv, tv) = w2c.to_colmap();
        let again = raul::geometry::pose::WorldToCamera::from_colmap(qv, tv);
        prop_assert!((again.center() - w2c.center()).norm() < 1e-9 * (1.0 + c.norm()));
        // A similarity moves the centre like a point and turns the viewing direction.
        let moved = s.apply_pose(&c2w);
        prop_assert!((moved.center() - s.apply(&c2w.center())).norm() < 1e-9 * (1.0 + moved.center().coords.norm()));
        let dir = s.rotation * c2w.viewing_direction();
        prop_assert!((moved.viewing_direction() - dir).norm() < 1e-9);
    }
}

/// A wandering exploration: a sum of sines with random amplitudes, frequencies and phases,
/// sampled at `rate` Hz for `duration` s.
#[derive(Debug, Clone)]
struct Wander {
    amp: [f64; 6],
    freq: [f64; 6],
    phase: [f64; 6],
}

fn wander() -> impl Strategy<Value = Wander> {
    (
        prop::array::uniform6(0.5f64..10.0),
        prop::array::uniform6(0.05f64..1.2),
        prop::array::uniform6(0.0f64..std::f64::consts::TAU),
    )
        .prop_map(|(amp, freq, phase)| Wander { amp, freq, phase })
}

impl Wander {
    fn pose(&self, t: f64) -> (Point3<f64>, UnitQuaternion<f64>) {
        let w = |k: usize| self.amp[k] * (self.freq[k] * t + self.phase[k]).sin();
        let p = Point3::new(w(0), w(1), w(2) + 2.0 * t);
        let q = UnitQuaternion::from_euler_angles(0.05 * w(3), 0.05 * w(4), 0.05 * w(5) + 0.2 * t);
        (p, q)
    }
}

fn options() -> MetricsOptions {
    MetricsOptions {
        resample_hz: 30.0,
        max_gap_s: 0.5,
        max_speed_mm_s: 1.0e6,
        lowpass_hz: None,
        lowpass_order: 4,
    }
}

fn trajectory(ts: &[f64], poses: &[(Point3<f64>, UnitQuaternion<f64>)]) -> Trajectory {
    let poses: Vec<_> = ts
        .iter()
        .zip(poses)
        .map(|(&t, &(p, q))| (t, p, q))
        .collect();
    common::ct_trajectory(&poses, 0..0)
}

fn ldlj(
    ts: &[f64],
    poses: &[(Point3<f64>, UnitQuaternion<f64>)],
    o: &MetricsOptions,
) -> (f64, f64) {
    let m = compute_metrics(&trajectory(ts, poses), None, o).expect("metrics");
    (m.ldlj_t.expect("LDLJ_t"), m.ldlj_a.expect("LDLJ_a"))
}

proptest! {
    #![proptest_config(config(48))]

    #[test]
    fn ldlj_is_invariant_to_rigid_motion_scale_and_replay_speed(
        path in wander(),
        world in (rotation(), vector(300.0)),
        camera in rotation(),
        scale in 0.1f64..10.0,
        speed in 0.25f64..4.0,
    ) {
        let ts: Vec<f64> = (0..=150).map(|k| k as f64 / 10.0).collect();
        let poses: Vec<_> = ts.iter().map(|&t| path.pose(t)).collect();
        let o = options();
        let (bt, ba) = ldlj(&ts, &poses, &o);
        prop_assert!(bt.is_finite() && ba.is_finite());
        let tol = |x: f64| 1e-6 * (1.0 + x.abs());

        // The whole trajectory moved rigidly, and the camera turned in its own frame.
        let g = Isometry3::from_parts(world.1.into(), world.0);
        let moved: Vec<_> = poses.iter().map(|(p, q)| (g * p, g.rotation * q * camera)).collect();
        let (mt, ma) = ldlj(&ts, &moved, &o);
        prop_assert!((mt - bt).abs() < tol(bt), "rigid motion: LDLJ_t {mt} vs {bt}");
        prop_assert!((ma - ba).abs() < tol(ba), "rigid motion: LDLJ_a {ma} vs {ba}");

        // Positions scaled (another reconstruction scale): LDLJ_t unchanged; rotations too.
        let scaled: Vec<_> = poses.iter().map(|(p, q)| (Point3::from(p.coords * scale), *q)).collect();
        let (st, sa) = ldlj(&ts, &scaled, &o);
        prop_assert!((st - bt).abs() < tol(bt), "scale {scale}: LDLJ_t {st} vs {bt}");
        prop_assert!((sa - ba).abs() < tol(ba), "scale {scale}: LDLJ_a {sa} vs {ba}");

        // The same path replayed faster or slower (gaps scaled alike). Exact while the grid
        // follows the samples (MIN_GRID_POINTS_PER_SAMPLE points per interval, i.e. samples at
        // ≥ 3 Hz with `resample_hz` 30); below, the fixed 30 Hz grid is relatively finer and
        // the result moves by the discretisation (seen: 0.2% at 2.5 Hz), so 1% there.
        let ts2: Vec<f64> = ts.iter().map(|t| t / speed).collect();
        let o2 = MetricsOptions { max_gap_s: o.max_gap_s / speed, ..o.clone() };
        let (rt, ra) = ldlj(&ts2, &poses, &o2);
        let sample_hz = 10.0 * speed;
        let follows = sample_hz * raul::metrics::MIN_GRID_POINTS_PER_SAMPLE >= o.resample_hz;
        let tol_r = |x: f64| if follows { tol(x) } else { 1e-2 * x.abs() };
        prop_assert!((rt - bt).abs() < tol_r(bt), "speed x{speed}: LDLJ_t {rt} vs {bt}");
        prop_assert!((ra - ba).abs() < tol_r(ba), "speed x{speed}: LDLJ_a {ra} vs {ba}");
    }
}

proptest! {
    #![proptest_config(config(2000))]

    /// A float written to a JSON artifact reads back as the same float (serde_json's
    /// `float_roundtrip`; without it a resumed run's metrics differed from a fresh run's in the
    /// last digit: a calyx tip read back from `anatomy/calyx_tree.json` 1 ulp off).
    #[test]
    fn floats_read_back_from_json_artifacts_are_the_floats_written(
        x in prop::num::f64::NORMAL | prop::num::f64::SUBNORMAL | prop::num::f64::ZERO,
    ) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.json");
        // Seen 1 ulp off with the default parser (a calyx tip coordinate of the tiny phantom).
        let values = vec![x, 11.691207410721843];
        raul::atomic::write_json_atomic(&path, &values).unwrap();
        let back: Vec<f64> = raul::atomic::read_json(&path).unwrap();
        prop_assert_eq!(back.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            values.iter().map(|v| v.to_bits()).collect::<Vec<_>>());
    }
}
