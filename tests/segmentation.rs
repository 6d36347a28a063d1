//! Labelmaps written by other tools (nibabel's NIfTI, pynrrd's Slicer-style `.seg.nrrd`; see
//! scripts/make-labelmap-fixtures) become surfaces whose volume, centerline and position match
//! the shapes they were drawn from.

mod common;

use std::path::{Path, PathBuf};

use nalgebra::{Point3, Vector3};
use raul::anatomy::centerline::{extract_centerline, CenterlineOptions};
use raul::geometry::isosurface::{labelmap_surface, SurfaceOptions};
use raul::geometry::labelmap::Labelmap;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/labelmaps")
        .join(name)
}

fn segment_distance(p: &Point3<f64>, a: &Point3<f64>, b: &Point3<f64>) -> f64 {
    let ab = b - a;
    let t = ((p - a).dot(&ab) / ab.norm_squared()).clamp(0.0, 1.0);
    (a + ab * t - p).norm()
}

fn pct(got: f64, want: f64) -> f64 {
    100.0 * (got - want).abs() / want
}

#[test]
fn a_rotated_anisotropic_nifti_capsule_has_its_volume_length_and_place() {
    // The shape of scripts/make-labelmap-fixtures (RAS, mm).
    let a = Point3::new(12.0, -8.0, 30.0);
    let b = a + Vector3::new(1.0, 2.0, 2.0) * (28.0 / 3.0);
    let r = 4.5;
    let map = Labelmap::read(&fixture("capsule-rotated.nii.gz")).unwrap();
    assert_eq!(map.format, "NIfTI-1");
    // Two structures and no names: RAUL must be told which, and says what there is.
    let e = map.select(None, None).unwrap_err();
    assert!(e.contains("3 (") && e.contains("7 ("), "{e}");
    assert!(map.select(Some(4), None).unwrap_err().contains("no voxel"));
    let (layer, value) = map.select(Some(3), None).unwrap();
    let (mesh, rep) =
        labelmap_surface(&map, layer, value, false, &SurfaceOptions::default()).unwrap();
    let exact = std::f64::consts::PI * r * r * (b - a).norm()
        + 4.0 / 3.0 * std::f64::consts::PI * r.powi(3);
    println!("{rep:?}, exact volume {exact:.1} mm³");
    assert_eq!(rep.open_edges, 0);
    assert!(
        pct(rep.mesh_volume_mm3, exact) < 2.0,
        "volume {} vs {exact}",
        rep.mesh_volume_mm3
    );
    // In the right place: the vertices are a radius from the axis (a wrong direction matrix,
    // spacing order or origin would put them millimetres off).
    let off: Vec<f64> = mesh
        .vertices()
        .iter()
        .map(|p| (segment_distance(p, &a, &b) - r).abs())
        .collect();
    let mean = off.iter().sum::<f64>() / off.len() as f64;
    let worst = off.iter().cloned().fold(0.0, f64::max);
    println!("off the capsule: mean {mean:.3} mm, worst {worst:.3} mm");
    assert!(mean < 0.1 && worst < 0.5, "mean {mean}, worst {worst}");
    // The centerline from the wall at one end (the apex of a's cap) runs cap centre to cap
    // centre (the lowest vertex would be on the side of the tilted cap).
    let apex = a - (b - a).normalize() * r;
    let c = extract_centerline(&mesh, Some(apex), &CenterlineOptions::default()).unwrap();
    let want = (b - a).norm();
    println!("centerline {:.3} mm vs {want:.3}", c.total_length_mm);
    assert!(
        pct(c.total_length_mm, want) < 2.0,
        "{} vs {want}",
        c.total_length_mm
    );
}

#[test]
fn a_slicer_segmentation_in_lps_gives_the_named_segment_in_ras() {
    // The shape of scripts/make-labelmap-fixtures, in LPS; RAUL's frame is RAS.
    let ras = |x: f64, y: f64, z: f64| Point3::new(-x, -y, z);
    let r = 4.0;
    let (bottom, top) = (ras(-5.0, 10.0, -20.0), ras(-5.0, 10.0, 25.0));
    let (joint, side) = (ras(-5.0, 10.0, 5.0), ras(17.0, 10.0, 5.0));
    let map = Labelmap::read(&fixture("t-junction.seg.nrrd")).unwrap();
    assert_eq!(map.format, "NRRD");
    assert!(map.file_frame.starts_with("LPS"), "{}", map.file_frame);
    assert_eq!(map.segments.len(), 2, "{:?}", map.segments);
    assert_eq!(map.select(None, Some("stone")).unwrap(), (0, 2));
    let e = map.select(None, Some("ureter")).unwrap_err();
    assert!(
        e.contains("\"collecting system\"") && e.contains("\"stone\""),
        "{e}"
    );
    let (layer, value) = map.select(None, Some("Collecting System")).unwrap();
    assert_eq!(value, 1);
    let (mesh, rep) =
        labelmap_surface(&map, layer, value, false, &SurfaceOptions::default()).unwrap();
    assert_eq!(rep.open_edges, 0);
    // The union's volume by integrating its indicator on a fine grid (0.1 mm: the error of
    // this sum is far below the 2% tolerance).
    let inside = |p: &Point3<f64>| {
        segment_distance(p, &bottom, &top) <= r || segment_distance(p, &joint, &side) <= r
    };
    let h: f64 = 0.1;
    let (lo, hi) = (
        Point3::new(-26.0, -15.0, -25.0),
        Point3::new(10.0, -5.0, 30.0),
    );
    let mut n = 0usize;
    let steps = ((hi - lo) / h).map(|v: f64| v.ceil() as usize);
    for k in 0..steps.z {
        for j in 0..steps.y {
            for i in 0..steps.x {
                let p = lo + Vector3::new(i as f64 + 0.5, j as f64 + 0.5, k as f64 + 0.5) * h;
                n += inside(&p) as usize;
            }
        }
    }
    let exact = n as f64 * h * h * h;
    println!("{rep:?}, integrated volume {exact:.1} mm³");
    assert!(
        pct(rep.mesh_volume_mm3, exact) < 2.0,
        "volume {} vs {exact}",
        rep.mesh_volume_mm3
    );
    let off = mesh
        .vertices()
        .iter()
        .map(|p| {
            (segment_distance(p, &bottom, &top).min(segment_distance(p, &joint, &side)) - r).abs()
        })
        .sum::<f64>()
        / mesh.vertices().len() as f64;
    println!("off the surface: mean {off:.3} mm");
    assert!(off < 0.15, "mean {off} mm");
    // Centerline: trunk cap centre to cap centre, plus the branch from the trunk's axis to
    // its cap centre.
    let c = extract_centerline(&mesh, None, &CenterlineOptions::default()).unwrap();
    let want = (top - bottom).norm() + (side - joint).norm();
    println!(
        "centerline {:.3} mm vs {want:.3}, {} ends",
        c.total_length_mm,
        c.end_points.len()
    );
    assert_eq!(c.end_points.len(), 2);
    assert!(
        pct(c.total_length_mm, want) < 2.0,
        "{} vs {want}",
        c.total_length_mm
    );
}

#[test]
fn a_file_that_is_not_a_labelmap_is_refused_with_its_name() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("broken.nrrd");
    std::fs::write(&p, "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 4 4\n\n").unwrap();
    let e = Labelmap::read(&p).unwrap_err().to_string();
    assert!(e.contains("broken.nrrd") && e.contains("sizes"), "{e}");
    assert_eq!(Labelmap::read(&p).unwrap_err().exit_code(), 2);
    let p = dir.path().join("short.nrrd");
    std::fs::write(
        &p,
        "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 4 4 4\nspacings: 1 1 1\nencoding: raw\n\nabc",
    )
    .unwrap();
    let e = Labelmap::read(&p).unwrap_err().to_string();
    assert!(e.contains("3 bytes") && e.contains("64"), "{e}");
    let p = dir.path().join("ct.mha");
    std::fs::write(&p, "x").unwrap();
    let e = Labelmap::read(&p).unwrap_err().to_string();
    assert!(e.contains(".nii.gz"), "{e}");
}

#[test]
fn a_phantom_with_only_a_segmentation_runs_to_a_report_with_the_3d_view() {
    // The tiny phantom as a lab hands it over: its Slicer segmentation, videos, no mesh and no
    // landmarks (phantom-segmentation.toml, written by raul synth); the shared reference is
    // reused, everything after it is computed.
    let shared = common::tiny_reference();
    let phantom = common::tiny_phantom();
    let ws_dir = common::scratch("segmentation_run");
    for sub in ["frames", "reference", "stages"] {
        common::copy_dir(&shared.phantom.workspace.join(sub), &ws_dir.join(sub));
    }
    let text = std::fs::read_to_string(phantom.join("phantom-segmentation.toml")).unwrap();
    assert!(
        !text.contains("[[ct.landmarks]]") && !text.contains("mesh ="),
        "{text}"
    );
    let text = common::only_p01(text.replace(
        "workspace = \"workspace-segmentation\"",
        &format!("workspace = \"{}\"", ws_dir.display()),
    ));
    let cfg = phantom.join("phantom-segmentation-run.toml");
    std::fs::write(&cfg, text).unwrap();
    let (code, out, err) = common::raul_run(&["run", cfg.to_str().unwrap()]);
    println!("{out}");
    assert_eq!(code, 0, "{out}\n{err}");
    assert!(out.contains("report.html"), "{out}");
    let config = raul::config::PhantomConfig::load(&cfg).unwrap();
    let ws = raul::workspace::Workspace::new(&config.phantom.workspace);

    // The surface: made from the segmentation, in RAS, with the synthetic mesh's volume.
    let surface: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ws.ct_surface_json()).unwrap()).unwrap();
    assert_eq!(surface["coordinates"], "RAS");
    assert_eq!(surface["segment"], "collecting system");
    assert_eq!(config.ct.as_ref().unwrap().mesh, ws.ct_surface_ply());
    let volume = |m: &raul::geometry::mesh::TriMesh| {
        raul::geometry::isosurface::enclosed_volume(m.vertices(), m.triangles())
    };
    let ours = volume(&raul::geometry::mesh::TriMesh::read(&ws.ct_surface_ply()).unwrap());
    let synth =
        volume(&raul::geometry::mesh::TriMesh::read(&phantom.join("ct/surface.stl")).unwrap());
    println!("volume from the segmentation {ours:.1} mm³, synthetic mesh {synth:.1} mm³");
    assert!(pct(ours, synth) < 2.0, "{ours} vs {synth}");

    // Registered without landmarks where the truth puts the reference.
    let reg = raul::pipeline::register::RegistrationFile::read(&ws.model_to_ct_json()).unwrap();
    assert!(reg.landmark_pairs.is_empty());
    assert!(!reg.registration.global.as_ref().unwrap().ambiguous);
    let model = raul::colmap::model::Reconstruction::read(&ws.reference_model()).unwrap();
    let rg = &config.registration;
    let points = raul::pipeline::register::reliable_points(
        &model,
        rg.min_track_length,
        rg.max_reprojection_error_px,
    );
    let (truth, est) = (
        common::model_to_ct_truth(&config),
        reg.registration.model_to_ct(),
    );
    let d = points
        .iter()
        .map(|p| (truth.apply(p) - est.apply(p)).norm())
        .sum::<f64>()
        / points.len() as f64;
    println!(
        "registration vs truth: {d:.3} mm mean over {} points",
        points.len()
    );
    assert!(d < 1.0, "{d} mm");

    // The report's 3-D view in a real browser: no console message, the path and the calyces.
    let report = ws.root().join("report.html");
    let run = common::chromium(&report, &ws_dir.join("report.png"), 1300);
    println!("screenshot: {}", run.screenshot.display());
    assert!(run.console.is_empty(), "console: {:?}", run.console);
    let drawn = common::view_attribute(&run.dom, "view-phantom", "data-drawn")
        .unwrap_or_else(|| panic!("the view did not draw"));
    println!("drawn: {drawn}");
    let traj = raul::trajectory::Trajectory::read_csv(&ws.trajectory_csv("p01")).unwrap();
    let points_drawn: usize = drawn
        .split(", ")
        .find_map(|s| s.strip_suffix(" points"))
        .and_then(|n| n.parse().ok())
        .unwrap();
    assert_eq!(points_drawn, traj.num_localized(), "{drawn}");
    assert!(points_drawn > 0);
    let metrics: raul::metrics::Metrics = raul::atomic::read_json(&ws.metrics_json("p01")).unwrap();
    let calyces = metrics.anatomy.as_ref().map_or(0, |a| a.calyces_total);
    assert!(calyces > 0);
    assert!(drawn.ends_with(&format!(" {calyces} calyces")), "{drawn}");
}
