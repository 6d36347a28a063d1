//! Metrics checked against the truth (issue #18): on a synthetic phantom, `raul metrics` also
//! computes every metric on the ground-truth trajectory of the same frames. Here the
//! "localized" trajectory of each tiny query is its truth with a burst of frames missing (no
//! COLMAP), and the truth block of `metrics.json` is compared with an independent computation
//! from `truth/<id>_poses.csv` under the conventions `metrics.json` states.

mod common;

use std::path::Path;

use nalgebra::{DMatrix, DVector, Point3, UnitQuaternion, Vector3};
use raul::trajectory::Trajectory;

type Truth = Vec<(f64, Point3<f64>, UnitQuaternion<f64>)>;

fn with_gap(truth: &Truth, gap: std::ops::Range<usize>) -> Trajectory {
    common::ct_trajectory(truth, gap)
}

/// Natural cubic spline through (t, y) evaluated at `x`, from a dense solve of the knots'
/// second derivatives (not the library's tridiagonal sweep).
fn spline_eval(t: &[f64], y: &[Vector3<f64>], x: &[f64]) -> Vec<Vector3<f64>> {
    let n = t.len();
    let h: Vec<f64> = t.windows(2).map(|w| w[1] - w[0]).collect();
    let mut a = DMatrix::<f64>::zeros(n, n);
    a[(0, 0)] = 1.0;
    a[(n - 1, n - 1)] = 1.0;
    for i in 1..n - 1 {
        a[(i, i - 1)] = h[i - 1];
        a[(i, i)] = 2.0 * (h[i - 1] + h[i]);
        a[(i, i + 1)] = h[i];
    }
    let lu = a.lu();
    let mut m = vec![Vector3::zeros(); n];
    for d in 0..3 {
        let mut b = DVector::<f64>::zeros(n);
        for i in 1..n - 1 {
            b[i] = 6.0 * ((y[i + 1][d] - y[i][d]) / h[i] - (y[i][d] - y[i - 1][d]) / h[i - 1]);
        }
        let s = lu.solve(&b).unwrap();
        for i in 0..n {
            m[i][d] = s[i];
        }
    }
    x.iter()
        .map(|&xv| {
            let mut i = 0;
            while i + 2 < n && t[i + 1] <= xv {
                i += 1;
            }
            let hi = h[i];
            let (p, q) = ((t[i + 1] - xv) / hi, (xv - t[i]) / hi);
            y[i] * p
                + y[i + 1] * q
                + (m[i] * (p.powi(3) - p) + m[i + 1] * (q.powi(3) - q)) * (hi * hi / 6.0)
        })
        .collect()
}

/// ∫‖d³x/dt³‖² dt by third forward differences on the grid, weights dt inside and 2 dt for
/// the first and last difference (as `metrics.json`'s conventions.derivatives says).
fn jerk_integral(x: &[Vector3<f64>], dt: f64) -> f64 {
    let m = x.len() - 3;
    (0..m)
        .map(|k| {
            let j = (x[k + 3] - 3.0 * x[k + 2] + 3.0 * x[k + 1] - x[k]) / dt.powi(3);
            let w = if k == 0 || k == m - 1 { 2.0 } else { 1.0 };
            j.norm_squared() * w * dt
        })
        .sum()
}

struct Independent {
    duration_s: f64,
    path_length_mm: f64,
    ldlj_t: f64,
    ldlj_a: f64,
}

/// The metrics of a complete truth trajectory (one segment: no gap, no jump) at resample rate
/// `resample_hz`.
fn independent(truth: &Truth, resample_hz: f64) -> Independent {
    let t: Vec<f64> = truth.iter().map(|x| x.0).collect();
    let p: Vec<Vector3<f64>> = truth.iter().map(|x| x.1.coords).collect();
    let duration = t[t.len() - 1] - t[0];
    let mut length = 0.0;
    let mut angle = 0.0;
    let mut theta = vec![Vector3::zeros()];
    for w in truth.windows(2) {
        length += (w[1].1 - w[0].1).norm();
        angle += w[0].2.angle_to(&w[1].2);
        let step = (w[0].2.inverse() * w[1].2).scaled_axis();
        theta.push(theta[theta.len() - 1] + step);
    }
    let mut steps: Vec<f64> = t.windows(2).map(|w| w[1] - w[0]).collect();
    steps.sort_by(f64::total_cmp);
    let rate = resample_hz.max(10.0 / steps[steps.len() / 2]);
    let n = ((duration * rate) - 1e-9).ceil() as usize;
    let dt = duration / n as f64;
    let grid: Vec<f64> = (0..=n)
        .map(|k| {
            if k == n {
                t[t.len() - 1]
            } else {
                t[0] + k as f64 * dt
            }
        })
        .collect();
    let jp = jerk_integral(&spline_eval(&t, &p, &grid), dt);
    let ja = jerk_integral(&spline_eval(&t, &theta, &grid), dt);
    Independent {
        duration_s: duration,
        path_length_mm: length,
        ldlj_t: (duration.powi(5) / (length * length) * jp).ln(),
        ldlj_a: (duration.powi(5) / (angle * angle) * ja).ln(),
    }
}

#[test]
fn metrics_on_the_truth_equal_an_independent_computation() {
    let scratch = common::scratch("truth_metrics");
    let dir = common::tiny_phantom();
    let text = std::fs::read_to_string(dir.join("phantom.toml")).unwrap();
    let text = text.replace(
        "workspace = \"workspace\"",
        &format!("workspace = \"{}\"", scratch.join("ws").display()),
    );
    let cfg = dir.join("phantom-truth-metrics.toml");
    std::fs::write(&cfg, text).unwrap();
    let config = raul::config::PhantomConfig::load(&cfg).unwrap();
    let ws = raul::workspace::Workspace::new(&config.phantom.workspace);
    assert!(!config.query.is_empty());
    for q in &config.query {
        let truth = common::truth_poses(&dir, &q.id);
        with_gap(&truth, 12..20)
            .write_csv(&ws.trajectory_csv(&q.id))
            .unwrap();
    }
    let c = cfg.to_str().unwrap();
    let (rc, _, err) = common::raul_run(&["centerline", c]);
    assert_eq!(rc, 0, "{err}");
    let (rc, out, err) = common::raul_run(&["metrics", c]);
    assert_eq!(rc, 0, "{err}");
    println!("{out}");
    assert!(
        out.contains("truth"),
        "the table shows the truth rows: {out}"
    );

    let centerline: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ws.centerline_json()).unwrap()).unwrap();
    let lc = centerline["total_length_mm"].as_f64().unwrap();
    for q in &config.query {
        let m: raul::metrics::Metrics =
            serde_json::from_slice(&std::fs::read(ws.metrics_json(&q.id)).unwrap()).unwrap();
        let t = m
            .truth
            .as_ref()
            .expect("a truth block for a synthetic query");
        // The localized trajectory lost 8 frames; the truth of the same frames has them all.
        assert_eq!(m.frames.localized, m.frames.total - 8);
        assert_eq!(t.frames.localized, t.frames.total);
        assert_eq!(t.frames.total, m.frames.total);
        for v in [
            t.ldlj_t,
            t.ldlj_a,
            t.path_length_norm,
            t.duration_adj_s_per_mm,
        ] {
            assert!(v.is_some_and(f64::is_finite), "{}: {v:?}", q.id);
        }
        assert!(t.truth.is_none());
        assert_eq!(t.conventions, m.conventions);

        let truth = common::truth_poses(&dir, &q.id);
        let ind = independent(&truth, config.metrics.resample_hz);
        println!(
            "{}: truth T {} s L {} mm LDLJ_t {} LDLJ_a {} | independent T {} L {} LDLJ_t {} \
             LDLJ_a {} | localized LDLJ_t {:?}",
            q.id,
            t.duration_s,
            t.path_length_mm,
            t.ldlj_t.unwrap(),
            t.ldlj_a.unwrap(),
            ind.duration_s,
            ind.path_length_mm,
            ind.ldlj_t,
            ind.ldlj_a,
            m.ldlj_t
        );
        assert_eq!(t.duration_s, ind.duration_s, "{}: duration", q.id);
        assert_eq!(
            t.path_length_mm, ind.path_length_mm,
            "{}: path length",
            q.id
        );
        assert_eq!(t.path_length_norm, Some(ind.path_length_mm / lc));
        assert_eq!(t.duration_adj_s_per_mm, Some(ind.duration_s / lc));
        assert!((t.ldlj_t.unwrap() - ind.ldlj_t).abs() < 1e-6, "{}", q.id);
        assert!((t.ldlj_a.unwrap() - ind.ldlj_a).abs() < 1e-6, "{}", q.id);
        // The gap is interpolated in the localized metrics: they differ from the truth.
        assert_ne!(m.ldlj_t, t.ldlj_t);
    }
    // metrics.csv carries the truth columns.
    let csv = std::fs::read_to_string(ws.root().join("metrics.csv")).unwrap();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let k = header.iter().position(|h| *h == "truth_ldlj_t").unwrap();
    for line in csv.lines().skip(1) {
        let cells: Vec<&str> = line.split(',').collect();
        assert!(cells[k].parse::<f64>().unwrap().is_finite(), "{line}");
    }
    let _ = std::fs::remove_file(Path::new(&cfg));
}
