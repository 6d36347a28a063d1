//! Stage 1.1 on the shared `tiny` synthetic phantom, with the real COLMAP.

mod common;

use raul::atomic::read_json;
use raul::features::retrieval::{Index, Vocabulary};
use raul::geometry::sim3::umeyama;
use raul::pipeline::reference::{load_descriptors, SfmSummary};
use raul::video::FrameSet;
use raul::workspace::Workspace;

#[test]
fn reference_registers_most_frames_where_they_truly_are() {
    let config = common::tiny_reference();
    let ws = Workspace::new(&config.phantom.workspace);
    let summary: SfmSummary = read_json(&ws.reference_dir().join("summary.json")).unwrap();
    println!(
        "tiny reference: {}/{} frames ({:.1}%), {} points, {:.0} keypoints per frame, other models {:?}",
        summary.registered, summary.frames, summary.registered_pct, summary.points, summary.mean_keypoints, summary.other_models
    );
    assert!(summary.registered_pct >= 90.0, "{summary:?}");

    let (est, gt) = common::reference_centres_and_truth(&config);
    let sim = umeyama(&est, &gt, true).unwrap();
    let rmse = raul::geometry::sim3::alignment_rmse(&sim, &est, &gt);
    let extent = common::extent(&gt);
    println!(
        "reference centre RMSE {rmse:.3} mm = {:.2}% of the {extent:.1} mm extent",
        100.0 * rmse / extent
    );
    assert!(rmse < 0.02 * extent, "RMSE {rmse} mm, extent {extent} mm");
}

#[test]
fn retrieval_finds_temporal_neighbours() {
    let config = common::tiny_reference();
    let ws = Workspace::new(&config.phantom.workspace);
    let set = FrameSet::load(&ws.frames_dir("reference")).unwrap();
    let db =
        raul::colmap::database::Database::open(&ws.reference_dir().join("database.db")).unwrap();
    let names: Vec<String> = set.frames.iter().map(|f| set.colmap_name(f)).collect();
    let (_, desc) = load_descriptors(&db, &names, config.features.extractor).unwrap();
    let voc = Vocabulary::load(&ws.reference_dir().join("vocabulary.bin")).unwrap();
    let words: Vec<Vec<u32>> = desc.iter().map(|d| voc.words(d)).collect();
    let index = Index::build(voc.num_words(), &words);
    let (k, window) = (
        config.retrieval.top_k_same_video as usize,
        config.retrieval.temporal_window as usize,
    );
    let hits = words
        .iter()
        .enumerate()
        .filter(|(i, w)| {
            index
                .top_k(w, k, |j| j == *i)
                .iter()
                .any(|(j, _)| j.abs_diff(*i) <= window)
        })
        .count();
    let share = hits as f64 / words.len() as f64;
    println!(
        "retrieval: {:.1}% of reference frames have a temporal neighbour among their top {k}",
        100.0 * share
    );
    assert!(share > 0.8, "{share}");
}

#[test]
fn a_reference_that_does_not_reconstruct_says_what_to_try_and_keeps_its_features() {
    // A peak threshold far too high: almost no features.
    let config = common::tiny_workspace("reference_fails", |t| {
        t + "\n[sift]\npeak_threshold = 0.2\n"
    });
    let ws = Workspace::new(&config.phantom.workspace);
    let e = raul::pipeline::reference::run(
        &config,
        &ws,
        &common::colmap(),
        false,
        &raul::pipeline::Progress::none(),
    )
    .unwrap_err();
    let m = e.to_string();
    println!("{m}");
    assert_eq!(e.exit_code(), 2, "{m}");
    assert!(
        m.contains("does not reconstruct") && m.contains("peak_threshold"),
        "{m}"
    );
    assert!(
        ws.reference_dir().join("features.db").is_file(),
        "features are kept for the next try"
    );
    assert!(ws.frames_dir("reference").join("000000.png").is_file());
}

#[test]
fn rust_verification_agrees_with_colmaps_and_does_not_depend_on_threads() {
    use raul::colmap::database::Database;
    use raul::config::Verifier;
    use raul::features::verify::agreement;
    use raul::pipeline::reference::{compare_verifiers, verify};
    use raul::pipeline::Progress;

    let config = common::tiny_reference();
    let ws = Workspace::new(&config.phantom.workspace);
    let source = ws.reference_dir().join("database.db");
    let dir = common::scratch("verify_agreement");
    // Every pair with raw matches, by name.
    let db = Database::open(&source).unwrap();
    let names: std::collections::HashMap<_, _> = db
        .images()
        .unwrap()
        .into_iter()
        .map(|i| (i.image_id, i.name))
        .collect();
    let all = db.pairs_with_matches(1).unwrap();
    drop(db);
    let n = all.len();
    let list: String = all
        .iter()
        .map(|(a, b)| format!("{} {}\n", names[a], names[b]))
        .collect();
    let pairs = dir.join("pairs.txt");
    std::fs::write(&pairs, list).unwrap();
    let colmap = common::colmap();
    let (colmap_s, raul_s, a) = compare_verifiers(&colmap, &source, &pairs, &config, &dir).unwrap();
    println!(
        "{n} pairs: {a:?}; RAUL/COLMAP time {:.3}",
        raul_s / colmap_s
    );
    assert!(
        a.verified_a > n / 2,
        "COLMAP verified {} of {n}",
        a.verified_a
    );
    assert!(
        a.verified_both as f64 >= 0.95 * a.verified_a as f64,
        "RAUL verified only {} of COLMAP's {}",
        a.verified_both,
        a.verified_a
    );
    assert!(
        a.verified_b as f64 <= 1.05 * a.verified_a as f64,
        "RAUL verified {} pairs, COLMAP {}",
        a.verified_b,
        a.verified_a
    );
    assert!(a.inlier_jaccard > 0.9, "{a:?}");

    // The same inliers with one thread as with two.
    let run = |name: &str, threads: usize| {
        let p = dir.join(name);
        std::fs::copy(&source, &p).unwrap();
        Database::open(&p)
            .unwrap()
            .delete_all_two_view_geometries()
            .unwrap();
        let mut c = config.clone();
        c.matching.verifier = Verifier::Raul;
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| verify(&colmap, &p, &pairs, &c, &Progress::none()))
            .unwrap();
        Database::open(&p).unwrap()
    };
    let same = agreement(&run("one.db", 1), &run("two.db", 2)).unwrap();
    assert_eq!(same.verified_a, same.verified_both);
    assert_eq!(same.verified_b, same.verified_both);
    assert_eq!(same.inlier_jaccard, 1.0);
}
