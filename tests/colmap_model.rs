//! Model I/O against COLMAP itself: RAUL writes `.bin`, `colmap model_converter` turns it
//! into `.txt` (and back), RAUL reads it, and nothing changed.

mod common;

use nalgebra::{UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use raul::colmap::camera::{Camera, CameraModel};
use raul::colmap::model::{Image, Point2D, Point3D, Reconstruction};
use raul::colmap::runner::ColmapCommand;
use raul::geometry::pose::CameraToWorld;

/// A consistent random model: every track entry points at a 2-D point that points back.
fn random_model(seed: u64) -> Reconstruction {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut r = Reconstruction::default();
    r.cameras.insert(
        1,
        Camera::new(
            CameraModel::Opencv,
            320,
            240,
            vec![210.5, 209.75, 160.0, 120.0, -0.21, 0.043, 0.0011, -0.0007],
        ),
    );
    r.cameras.insert(
        2,
        Camera::new(
            CameraModel::Pinhole,
            200,
            200,
            vec![150.0, 150.0, 100.0, 100.0],
        ),
    );
    for id in [3u32, 1, 7, 4, 9] {
        let q = UnitQuaternion::from_euler_angles(
            rng.gen_range(-3.0..3.0),
            rng.gen_range(-1.5..1.5),
            rng.gen_range(-3.0..3.0),
        );
        let c = nalgebra::Point3::new(
            rng.gen_range(-5.0..5.0),
            rng.gen_range(-5.0..5.0),
            rng.gen_range(-5.0..5.0),
        );
        let mut im = Image {
            image_id: id,
            qvec: [1.0, 0.0, 0.0, 0.0],
            tvec: [0.0; 3],
            camera_id: if id % 2 == 0 { 2 } else { 1 },
            name: format!("reference/{id:06}.png"),
            points2d: (0..30)
                .map(|_| Point2D {
                    xy: [rng.gen_range(0.0..320.0), rng.gen_range(0.0..240.0)],
                    point3d_id: None,
                })
                .collect(),
        };
        im.set_world_to_camera(&CameraToWorld::from_center_rotation(c, q).inverse());
        r.images.insert(id, im);
    }
    let ids: Vec<u32> = r.images.keys().copied().collect();
    for pid in 1..=40u64 {
        let mut track = Vec::new();
        for &iid in &ids {
            if rng.gen_bool(0.5) {
                let im = r.images.get_mut(&iid).unwrap();
                let free: Vec<usize> = (0..im.points2d.len())
                    .filter(|&k| im.points2d[k].point3d_id.is_none())
                    .collect();
                let k = free[rng.gen_range(0..free.len())];
                im.points2d[k].point3d_id = Some(pid);
                track.push((iid, k as u32));
            }
        }
        if track.len() >= 2 {
            let p = Vector3::new(
                rng.gen_range(-1.0..1.0),
                rng.gen_range(-1.0..1.0),
                rng.gen_range(-1.0..1.0),
            );
            r.points3d.insert(
                pid,
                Point3D {
                    xyz: [p.x, p.y, p.z],
                    rgb: [rng.gen(), rng.gen(), rng.gen()],
                    error: rng.gen_range(0.0..2.0),
                    track,
                },
            );
        } else {
            for (iid, k) in track {
                r.images.get_mut(&iid).unwrap().points2d[k as usize].point3d_id = None;
            }
        }
    }
    r
}

fn convert(input: &std::path::Path, output: &std::path::Path, ty: &str) {
    std::fs::create_dir_all(output).unwrap();
    common::run_colmap(
        ColmapCommand::new("model_converter")
            .path("input_path", input)
            .path("output_path", output)
            .opt("output_type", ty),
    );
}

#[test]
fn model_round_trips_through_colmap_model_converter() {
    let dir = common::scratch("model_round_trip");
    let model = random_model(11);
    assert!(model.points3d.len() > 10);

    model.write_bin(&dir.join("bin")).unwrap();
    convert(&dir.join("bin"), &dir.join("txt"), "TXT");
    let from_txt = Reconstruction::read(&dir.join("txt")).unwrap();
    assert_eq!(
        first_difference(&model, &from_txt),
        None,
        "bin written by RAUL -> txt by COLMAP -> read by RAUL"
    );

    model.write_txt(&dir.join("txt_raul")).unwrap();
    convert(&dir.join("txt_raul"), &dir.join("bin_colmap"), "BIN");
    let from_bin = Reconstruction::read(&dir.join("bin_colmap")).unwrap();
    assert_eq!(
        first_difference(&model, &from_bin),
        None,
        "txt written by RAUL -> bin by COLMAP -> read by RAUL"
    );
}

/// Name the first difference instead of printing two whole models.
fn first_difference(a: &Reconstruction, b: &Reconstruction) -> Option<String> {
    if a.cameras != b.cameras {
        return Some(format!("cameras {:?} vs {:?}", a.cameras, b.cameras));
    }
    for (id, im) in &a.images {
        match b.images.get(id) {
            None => return Some(format!("image {id} missing")),
            // COLMAP re-normalises qvec on reading (last-bit changes); all else is exact.
            Some(o) if !(same_qvec(&o.qvec, &im.qvec) && Image { qvec: im.qvec, ..o.clone() } == *im) => {
                return Some(format!(
                    "image {id}: q {:?} vs {:?}, t {:?} vs {:?}, cam {} vs {}, name {} vs {}, pts equal {}",
                    im.qvec, o.qvec, im.tvec, o.tvec, im.camera_id, o.camera_id, im.name, o.name, im.points2d == o.points2d
                ))
            }
            _ => {}
        }
    }
    for (id, p) in &a.points3d {
        match b.points3d.get(id) {
            None => return Some(format!("point {id} missing")),
            Some(o) if o != p => return Some(format!("point {id}: {p:?} vs {o:?}")),
            _ => {}
        }
    }
    (a.images.len() != b.images.len() || a.points3d.len() != b.points3d.len())
        .then(|| "sizes differ".to_string())
}

fn same_qvec(a: &[f64; 4], b: &[f64; 4]) -> bool {
    a.iter()
        .zip(b)
        .all(|(x, y)| (x - y).abs() <= 4.0 * f64::EPSILON)
}
