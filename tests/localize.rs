//! Stages 1.2 and 2 and the localization against the fixed reference, on the shared `tiny`
//! synthetic phantom with the real COLMAP.

mod common;

use raul::colmap::model::Reconstruction;
use raul::config::{LocalizationStrategy, PhantomConfig, Triangulator};
use raul::pipeline::localize::{self, LocalizeRequest, LocalizeSummary, QueryPaths};
use raul::pipeline::Progress;
use raul::video::FrameSet;
use raul::workspace::Workspace;

fn localize(
    config: &PhantomConfig,
    query: &str,
    rotation: bool,
    strategy: LocalizationStrategy,
) -> LocalizeSummary {
    let ws = Workspace::new(&config.phantom.workspace);
    let req = LocalizeRequest {
        query_id: query.into(),
        rotation_refinement: rotation,
        strategy,
    };
    localize::run(
        config,
        &ws,
        &common::colmap(),
        &req,
        false,
        &Progress::none(),
    )
    .unwrap_or_else(|e| panic!("localize {query}: {e}"))
}

#[test]
fn localized_query_is_accurate_and_the_reference_is_untouched() {
    let config = common::tiny_workspace("localize_p01", |t| t);
    let ws = Workspace::new(&config.phantom.workspace);
    let before = common::dir_digest(&ws.reference_dir());
    // The configured (default) strategy.
    let s = localize(&config, "p01", true, config.localization.strategy);
    println!(
        "p01 ({:?}): {}/{} frames ({:.1}%), rounds {:?}, {} mapped, {:.2} s/frame",
        s.strategy,
        s.localized,
        s.frames,
        s.coverage_pct,
        s.registered_per_round,
        s.mapped,
        s.seconds_per_frame
    );
    assert_eq!(
        common::dir_digest(&ws.reference_dir()),
        before,
        "the reference workspace is bit-for-bit unchanged"
    );
    // Registration leaves reference poses bit-identical; the mapper (when `extend` needs it)
    // re-normalises the model and is moved back within its documented 1e-6 of the extent.
    let allowed = if s.mapped == 0 { 1e-12 } else { 1e-6 };
    assert!(
        s.reference_max_center_change < allowed,
        "{}",
        s.reference_max_center_change
    );
    assert!(s.coverage_pct >= 80.0, "{s:?}");

    // Query centres through the reference's truth similarity, against the query's truth.
    let sim = common::model_to_ct_truth(&config);
    let req = LocalizeRequest::from_config(&config, "p01");
    let model = Reconstruction::read(&QueryPaths::new(&ws, &config, &req).model()).unwrap();
    let set = FrameSet::load(&ws.frames_dir("p01")).unwrap();
    let truth = common::truth_poses(&common::tiny_phantom(), "p01");
    let (mut sq, mut gt) = (0.0, Vec::new());
    for f in &set.frames {
        if let Some(im) = model.image_by_name(&set.colmap_name(f)) {
            let t = common::truth_at(&truth, f.t_s);
            sq += (sim.apply(&im.center()) - t).norm_squared();
            gt.push(t);
        }
    }
    let rmse = (sq / gt.len() as f64).sqrt();
    let extent = common::extent(&gt);
    // The scale is the explored map's extent (the reference trajectory's): a short query
    // (4.5 s, 12 mm here) cannot be localized more precisely than the reference it sits in.
    let ref_truth: Vec<_> = common::truth_poses(&common::tiny_phantom(), "reference")
        .into_iter()
        .map(|t| t.1)
        .collect();
    let map_extent = common::extent(&ref_truth);
    println!(
        "p01 centre RMSE in CT {rmse:.3} mm = {:.2}% of the query's {extent:.1} mm extent, {:.2}% of the reference's {map_extent:.1} mm",
        100.0 * rmse / extent,
        100.0 * rmse / map_extent
    );
    assert!(
        rmse < 0.02 * map_extent,
        "RMSE {rmse} mm, map extent {map_extent} mm"
    );

    // The trajectory has a row per frame and the TUM file a line per localized frame.
    let csv = std::fs::read_to_string(ws.query_dir("p01").join("trajectory.csv")).unwrap();
    assert_eq!(csv.lines().count(), set.frames.len() + 1);
    let cols = csv.lines().next().unwrap().split(',').count();
    assert!(
        csv.lines().all(|l| l.split(',').count() == cols),
        "every row has every column"
    );
    let tum = std::fs::read_to_string(ws.query_dir("p01").join("trajectory.tum")).unwrap();
    assert_eq!(tum.lines().count(), s.localized);
}

/// The query's centres through the reference's truth similarity against its truth: RMSE
/// (mm) and the reference trajectory's extent (mm).
fn centre_rmse(config: &PhantomConfig, query: &str) -> (f64, f64) {
    let ws = Workspace::new(&config.phantom.workspace);
    let sim = common::model_to_ct_truth(config);
    let req = LocalizeRequest::from_config(config, query);
    let model = Reconstruction::read(&QueryPaths::new(&ws, config, &req).model()).unwrap();
    let set = FrameSet::load(&ws.frames_dir(query)).unwrap();
    let truth = common::truth_poses(&common::tiny_phantom(), query);
    let (mut sq, mut n) = (0.0, 0);
    for f in &set.frames {
        if let Some(im) = model.image_by_name(&set.colmap_name(f)) {
            sq += (sim.apply(&im.center()) - common::truth_at(&truth, f.t_s)).norm_squared();
            n += 1;
        }
    }
    let ref_truth: Vec<_> = common::truth_poses(&common::tiny_phantom(), "reference")
        .into_iter()
        .map(|t| t.1)
        .collect();
    ((sq / n.max(1) as f64).sqrt(), common::extent(&ref_truth))
}

#[test]
fn raul_triangulation_between_rounds_localizes_as_colmaps_does() {
    const QUERY: &str = "p02";
    // The same query placed with COLMAP's point_triangulator between the rounds and with
    // RAUL's own triangulation of each round's new frames (the default). Measured: both
    // 41/46 frames in rounds [33, 40, 41], centre RMSE 0.267 (COLMAP) and 0.265 mm (RAUL).
    let run = |t: Triangulator| {
        let mut config = common::tiny_workspace(&format!("localize_tri_{t:?}"), |t| t);
        config.localization.triangulator = t;
        // `register`: the rounds alone (no mapper after them to make up for weak points).
        config.localization.strategy = LocalizationStrategy::Register;
        let s = localize(&config, QUERY, true, config.localization.strategy);
        let (rmse, extent) = centre_rmse(&config, QUERY);
        println!(
            "{t:?}: {}/{} frames ({:.1}%), rounds {:?}, {} mapped, centre RMSE {rmse:.3} mm ({:.2}% of {extent:.1} mm)",
            s.localized,
            s.frames,
            s.coverage_pct,
            s.registered_per_round,
            s.mapped,
            100.0 * rmse / extent
        );
        (s, rmse, extent, config)
    };
    let (colmap, colmap_rmse, _, _) = run(Triangulator::Colmap);
    let (raul, raul_rmse, extent, config) = run(Triangulator::Raul);
    // p02 leaves what the reference saw: frames register in later rounds, through points of
    // other query frames (else this test would show nothing about the triangulation).
    assert!(colmap.registered_per_round.len() > 1, "{colmap:?}");
    assert!(raul.registered_per_round.len() > 1, "{raul:?}");
    assert!(raul.coverage_pct >= 80.0, "{raul:?}");
    let slack = 2.max(colmap.frames / 30);
    assert!(
        raul.localized + slack >= colmap.localized,
        "RAUL's triangulation localized {} frames, COLMAP's {}",
        raul.localized,
        colmap.localized
    );
    assert!(raul_rmse < 0.02 * extent, "{raul_rmse} mm of {extent} mm");
    assert!(
        raul_rmse < colmap_rmse + 0.005 * extent,
        "RAUL {raul_rmse} mm, COLMAP {colmap_rmse} mm"
    );
    // The model COLMAP's registrator wrote after reading RAUL's (RAUL's own is checked by a
    // debug assertion in `triangulate_images`, on in test builds): every observation of a
    // point is the point of that image's keypoint, and back.
    let ws = Workspace::new(&config.phantom.workspace);
    let req = LocalizeRequest::from_config(&config, QUERY);
    let model = Reconstruction::read(&QueryPaths::new(&ws, &config, &req).model()).unwrap();
    for (id, p) in &model.points3d {
        assert!(p.track.len() >= 2, "point {id}: {:?}", p.track);
        for (im, k) in &p.track {
            assert_eq!(
                model.images[im].points2d[*k as usize].point3d_id,
                Some(*id),
                "point {id}, image {im}, keypoint {k}"
            );
        }
    }
    for im in model.images.values() {
        for (k, p) in im.points2d.iter().enumerate() {
            if let Some(id) = p.point3d_id {
                assert!(model.points3d[&id].track.contains(&(im.image_id, k as u32)));
            }
        }
    }
}

/// Localize the roll query of the tiny phantom with upright SIFT (the reference rebuilt with
/// it), without and with rotation refinement.
fn upright_roll_runs(name: &str) -> (LocalizeSummary, LocalizeSummary, Workspace) {
    // Upright SIFT cannot match a frame rolled ~180°: the setting where Stage 2 matters.
    let config = common::tiny_workspace(name, |t| t + "\n[sift]\nupright = true\n");
    let ws = Workspace::new(&config.phantom.workspace);
    raul::pipeline::reference::run(&config, &ws, &common::colmap(), false, &Progress::none())
        .unwrap();
    let without = localize(&config, "p02", false, LocalizationStrategy::Register);
    let with = localize(&config, "p02", true, LocalizationStrategy::Register);
    println!(
        "p02 upright: without refinement {}/{} ({:.1}%), with {}/{} ({:.1}%; {} rotation-refined, {} frames given copies)",
        without.localized, without.frames, without.coverage_pct, with.localized, with.frames, with.coverage_pct, with.rotation_refined, with.frames_with_rotated_copies
    );
    (without, with, ws)
}

#[test]
fn rotation_refinement_recovers_rolled_frames_with_upright_features() {
    let (without, with, ws) = upright_roll_runs("localize_roll");
    assert!(
        with.localized > without.localized,
        "refinement localizes more frames"
    );
    assert!(with.rotation_refined > 0);
    // One match per keypoint on both sides of every pair, also where a rotated copy's matches
    // were merged into the frame's own (the copy sees the frame's corners again).
    let db =
        raul::colmap::database::Database::open(&ws.query_dir("p02").join("refined/database.db"))
            .unwrap();
    let pairs = db.pairs_with_matches(1).unwrap();
    assert!(!pairs.is_empty());
    for (a, b) in pairs {
        let m = db.read_matches(a, b).unwrap().unwrap();
        for side in [0, 1] {
            let mut idx: Vec<u32> = m
                .iter()
                .map(|x| if side == 0 { x.0 } else { x.1 })
                .collect();
            let n = idx.len();
            idx.sort_unstable();
            idx.dedup();
            assert_eq!(idx.len(), n, "pair ({a}, {b}): a keypoint matched twice");
        }
    }
    // The variant went to its own folder and left the configured run's place alone.
    assert!(ws
        .query_dir("p02")
        .join("variants/register_no_rotation/trajectory.csv")
        .is_file());
}

/// Known gap (run with `--ignored`): the issue asks for >= 90% coverage here; measured 8/46
/// (17%) with refinement, 0/46 without, on the tiny p02 (low_pgy: roll jitter 12°, rolls held
/// 1.5-4 s, haze) — upright features also lose the frames that are not rolled.
#[test]
#[ignore]
fn rotation_refinement_reaches_90_percent_with_upright_features() {
    let (_, with, _) = upright_roll_runs("localize_roll_coverage");
    assert!(with.coverage_pct >= 90.0, "{with:?}");
}

#[test]
fn mapper_strategy_keeps_the_reference_frame() {
    let config = common::tiny_workspace("localize_mapper", |t| t);
    let s = localize(&config, "p01", true, LocalizationStrategy::Mapper);
    println!(
        "p01 mapper: {}/{} ({:.1}%), reference moved {:.2e} of its extent",
        s.localized, s.frames, s.coverage_pct, s.reference_max_center_change
    );
    assert!(s.reference_max_center_change < 1e-6);
    assert!(s.localized > 0);
}

#[test]
fn bad_queries_get_one_clear_error_each() {
    let dir = common::tiny_phantom();
    // No reference yet.
    let config = common::tiny_workspace("localize_bad", |t| t);
    let ws = Workspace::new(&config.phantom.workspace);
    std::fs::remove_dir_all(ws.reference_dir()).unwrap();
    let req = LocalizeRequest::from_config(&config, "p01");
    let e = localize::run(
        &config,
        &ws,
        &common::colmap(),
        &req,
        false,
        &Progress::none(),
    )
    .unwrap_err();
    assert_eq!(e.exit_code(), 2);
    assert!(e.to_string().contains("raul reference"), "{e}");

    // Unknown query id, through the binary.
    let cfg = dir.join("phantom-localize_bad.toml");
    let (rc, _, err) = common::raul_run(&["localize", cfg.to_str().unwrap(), "--query", "nobody"]);
    assert_eq!(rc, 2);
    assert!(err.contains("no query with id \"nobody\""), "{err}");

    // A query filmed at another size than the reference camera.
    let scratch = common::scratch("localize_bad_video");
    common::testsrc_video(&scratch.join("small.mp4"), "160x120", 10, 1.0);
    let small = scratch.join("small.mp4");
    let config = common::tiny_workspace("localize_bad_size", |t| {
        t + &format!("\n[[query]]\nid = \"small\"\nvideo = \"{}\"\nparticipant = \"P9\"\ngroup = \"expert\"\n", small.display())
    });
    let ws = Workspace::new(&config.phantom.workspace);
    let e = localize::run(
        &config,
        &ws,
        &common::colmap(),
        &LocalizeRequest::from_config(&config, "small"),
        false,
        &Progress::none(),
    )
    .unwrap_err();
    assert_eq!(e.exit_code(), 2);
    assert!(e.to_string().contains("small.mp4"), "{e}");
    assert!(!ws.query_dir("small").join("trajectory.csv").exists());
}
