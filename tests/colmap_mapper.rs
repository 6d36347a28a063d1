//! The database layer against the real mapper: a random scene with known poses is projected,
//! written into COLMAP's database by RAUL (no image files), verified by
//! `colmap matches_importer --match_type pairs`, reconstructed by `colmap mapper`, and read
//! back. Every camera must register where it truly is (up to a similarity).

mod common;

use std::collections::HashMap;

use nalgebra::{Point3, Rotation3, UnitQuaternion, Vector3};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_distr_free::gaussian;
use raul::colmap::camera::{Camera, CameraModel};
use raul::colmap::database::{Database, Keypoints};
use raul::colmap::model::Reconstruction;
use raul::colmap::runner::{ColmapCommand, ColmapProgress};
use raul::geometry::pose::CameraToWorld;
use raul::geometry::sim3::umeyama;
use raul::process::Failure;
use raul::Error;

/// Box-Muller, so the test needs no extra crate.
mod rand_distr_free {
    use rand::Rng;
    pub fn gaussian(rng: &mut impl Rng, sigma: f64) -> f64 {
        let (u1, u2): (f64, f64) = (rng.gen_range(f64::EPSILON..1.0), rng.gen());
        sigma * (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
}

/// A camera at `center` looking at the origin (y down in the image).
fn look_at_origin(center: Point3<f64>) -> CameraToWorld {
    let z = (-center.coords).normalize();
    let up = Vector3::new(0.0, -1.0, 0.0);
    let x = up.cross(&z).normalize();
    let y = z.cross(&x);
    let r = Rotation3::from_basis_unchecked(&[x, y, z]);
    CameraToWorld::from_center_rotation(center, UnitQuaternion::from_rotation_matrix(&r))
}

struct Scene {
    camera: Camera,
    poses: Vec<CameraToWorld>,
    /// Per image: keypoints (shuffled) and which scene point each keypoint is.
    observations: Vec<(Keypoints, Vec<usize>)>,
}

fn make_scene(seed: u64, num_images: usize, num_points: usize) -> Scene {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let camera = Camera::new(
        CameraModel::Pinhole,
        640,
        480,
        vec![500.0, 500.0, 320.0, 240.0],
    );
    let points: Vec<Point3<f64>> = (0..num_points)
        .map(|_| {
            Point3::new(
                rng.gen_range(-2.0..2.0),
                rng.gen_range(-2.0..2.0),
                rng.gen_range(-2.0..2.0),
            )
        })
        .collect();
    let poses: Vec<CameraToWorld> = (0..num_images)
        .map(|i| {
            let a = (-40.0 + 80.0 * i as f64 / (num_images - 1) as f64).to_radians();
            let c = Point3::new(8.0 * a.sin(), rng.gen_range(-1.0..1.0), -8.0 * a.cos());
            look_at_origin(c)
        })
        .collect();
    let observations = poses
        .iter()
        .map(|pose| {
            let w2c = pose.inverse();
            let mut obs: Vec<(f32, f32, usize)> = points
                .iter()
                .enumerate()
                .filter_map(|(k, p)| {
                    let px = camera.project(&w2c.to_camera(p).coords)?;
                    let (x, y) = (
                        px.x + gaussian(&mut rng, 0.05),
                        px.y + gaussian(&mut rng, 0.05),
                    );
                    (x > 0.0 && y > 0.0 && x < 640.0 && y < 480.0)
                        .then_some((x as f32, y as f32, k))
                })
                .collect();
            obs.shuffle(&mut rng);
            let kp = Keypoints::from_xy(obs.iter().map(|o| (o.0, o.1)));
            (kp, obs.iter().map(|o| o.2).collect())
        })
        .collect();
    Scene {
        camera,
        poses,
        observations,
    }
}

#[test]
fn database_written_by_raul_reconstructs_with_the_real_mapper() {
    let dir = common::scratch("db_vs_mapper");
    let colmap = common::colmap();
    let scene = make_scene(3, 15, 400);
    let db_path = dir.join("database.db");
    colmap.create_database(&db_path).unwrap();
    let mut db = Database::open(&db_path).unwrap();

    // Images go in out of name order; afterwards ids are only ever looked up by name.
    let mut order: Vec<usize> = (0..scene.poses.len()).collect();
    order.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(9));
    let name = |i: usize| format!("sim/{i:06}.png");
    db.transaction(|db| {
        let cam = db.add_camera(&scene.camera, true)?;
        for &i in &order {
            let id = db.add_image(&name(i), cam)?;
            db.write_keypoints(id, &scene.observations[i].0)?;
        }
        Ok(())
    })
    .unwrap();
    let ids: Vec<u32> = (0..scene.poses.len())
        .map(|i| db.image_id(&name(i)).unwrap().unwrap())
        .collect();

    let mut pairs = String::new();
    let mut expected = HashMap::new();
    db.transaction(|db| {
        for i in 0..ids.len() {
            for j in i + 1..ids.len() {
                let index_j: HashMap<usize, u32> = scene.observations[j]
                    .1
                    .iter()
                    .enumerate()
                    .map(|(k, &p)| (p, k as u32))
                    .collect();
                let m: Vec<(u32, u32)> = scene.observations[i]
                    .1
                    .iter()
                    .enumerate()
                    .filter_map(|(k, p)| index_j.get(p).map(|&kj| (k as u32, kj)))
                    .collect();
                // Half the pairs are written larger id first: the layer must orient them.
                if (i + j) % 2 == 0 {
                    db.write_matches(ids[i], ids[j], &m)?;
                } else {
                    let swapped: Vec<_> = m.iter().map(|&(a, b)| (b, a)).collect();
                    db.write_matches(ids[j], ids[i], &swapped)?;
                }
                if ids[i] < ids[j] {
                    expected.insert((ids[i], ids[j]), m);
                } else {
                    expected.insert((ids[j], ids[i]), m.iter().map(|&(a, b)| (b, a)).collect());
                }
                pairs += &format!("{} {}\n", name(i), name(j));
            }
        }
        Ok(())
    })
    .unwrap();
    for ((a, b), m) in &expected {
        assert_eq!(&db.read_matches(*a, *b).unwrap().unwrap(), m);
    }
    std::fs::write(dir.join("pairs.txt"), pairs).unwrap();

    let mut blocks = 0;
    colmap
        .run(
            &ColmapCommand::new("matches_importer")
                .path("database_path", &db_path)
                .path("match_list_path", &dir.join("pairs.txt"))
                .opt("match_type", "pairs"),
            &mut |p| {
                if let ColmapProgress::Matching { .. } = p {
                    blocks += 1
                }
            },
        )
        .unwrap();
    assert!(
        blocks > 0,
        "the progress parser saw COLMAP's `Matching block` lines"
    );
    let geometries = db.two_view_geometries().unwrap();
    assert_eq!(geometries.len(), expected.len(), "every pair verified");
    for g in &geometries {
        let m = &expected[&(g.image_id1, g.image_id2)];
        assert!(
            g.inliers.len() as f64 >= 0.9 * m.len() as f64,
            "pair {}-{}: {} of {}",
            g.image_id1,
            g.image_id2,
            g.inliers.len(),
            m.len()
        );
        // Inliers are a subset of what we wrote, oriented the same way.
        assert!(g.inliers.iter().all(|x| m.contains(x)));
    }

    std::fs::create_dir_all(dir.join("images")).unwrap();
    std::fs::create_dir_all(dir.join("sparse")).unwrap();
    let mut registered = 0;
    colmap
        .run(
            &ColmapCommand::new("mapper")
                .path("database_path", &db_path)
                .path("image_path", &dir.join("images"))
                .path("output_path", &dir.join("sparse"))
                .opt("Mapper.ba_refine_focal_length", "0")
                .opt("Mapper.ba_refine_principal_point", "0")
                .opt("Mapper.ba_refine_extra_params", "0")
                .opt("Mapper.num_threads", "2"),
            &mut |p| {
                if let ColmapProgress::RegisteringImage { .. } = p {
                    registered += 1
                }
            },
        )
        .unwrap();
    assert!(
        registered > 0,
        "the progress parser saw `Registering image #id (n)`"
    );

    let model = Reconstruction::read(&dir.join("sparse/0")).unwrap();
    assert_eq!(
        model.images.len(),
        scene.poses.len(),
        "every camera registers"
    );
    let mut est = Vec::new();
    let mut truth = Vec::new();
    for (i, pose) in scene.poses.iter().enumerate() {
        let im = model.image_by_name(&name(i)).unwrap();
        assert_eq!(im.image_id, ids[i]);
        est.push(im.center());
        truth.push(pose.center());
    }
    let sim = umeyama(&est, &truth, true).unwrap();
    let (lo, hi) = truth.iter().fold(
        (Vector3::repeat(f64::MAX), Vector3::repeat(f64::MIN)),
        |(lo, hi), p| (lo.inf(&p.coords), hi.sup(&p.coords)),
    );
    let scene_size = (hi - lo).norm();
    let worst = est
        .iter()
        .zip(&truth)
        .map(|(e, t)| (sim.apply(e) - t).norm())
        .fold(0.0, f64::max);
    println!(
        "scene size {scene_size:.3}, worst camera centre error {worst:.2e} ({:.2e} of the scene)",
        worst / scene_size
    );
    assert!(
        worst < 1e-3 * scene_size,
        "worst centre error {worst} vs scene size {scene_size}"
    );
}

#[test]
fn colmap_failures_are_typed_and_quote_colmap() {
    let dir = common::scratch("colmap_failures");
    let colmap = common::colmap();
    let db_path = dir.join("database.db");
    colmap.create_database(&db_path).unwrap();

    // An empty database: the mapper finds nothing and exits 1.
    std::fs::create_dir_all(dir.join("sparse")).unwrap();
    let e = colmap
        .run_quiet(
            &ColmapCommand::new("mapper")
                .path("database_path", &db_path)
                .path("image_path", &dir)
                .path("output_path", &dir.join("sparse")),
        )
        .unwrap_err();
    let Error::Tool(t) = &e else { panic!("{e}") };
    assert_eq!(t.failure(), Some(&Failure::ExitCode(1)), "{e}");
    assert!(e.to_string().contains("colmap mapper"), "{e}");
    assert!(e.to_string().contains("No images with matches"), "{e}");

    // A keypoint blob of the wrong size: COLMAP's CHECK aborts (rc 134).
    let db = Database::open(&db_path).unwrap();
    let cam = db
        .add_camera(
            &Camera::new(CameraModel::Pinhole, 100, 100, vec![90.0, 90.0, 50.0, 50.0]),
            true,
        )
        .unwrap();
    let a = db.add_image("a.png", cam).unwrap();
    let b = db.add_image("b.png", cam).unwrap();
    db.write_keypoints(
        a,
        &Keypoints::from_xy((0..20).map(|i| (i as f32, i as f32))),
    )
    .unwrap();
    // Raw matches but no geometry: matches_importer reads both keypoint blobs to verify them.
    db.write_matches(a, b, &(0..20).map(|i| (i, i)).collect::<Vec<_>>())
        .unwrap();
    drop(db);
    let conn = rusqlite::Connection::open(&db_path).unwrap();
    conn.execute(
        "INSERT INTO keypoints VALUES (?1, 20, 2, ?2)",
        rusqlite::params![b, vec![0u8; 36]],
    )
    .unwrap();
    drop(conn);
    std::fs::write(dir.join("pairs.txt"), "a.png b.png\n").unwrap();
    let e = colmap
        .run_quiet(
            &ColmapCommand::new("matches_importer")
                .path("database_path", &db_path)
                .path("match_list_path", &dir.join("pairs.txt"))
                .opt("match_type", "pairs"),
        )
        .unwrap_err();
    let Error::Tool(t) = &e else { panic!("{e}") };
    assert!(matches!(t.failure(), Some(Failure::CheckFailed(_))), "{e}");
    assert!(e.to_string().contains("Check failed"), "{e}");
}
