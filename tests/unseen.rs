//! Where the reference never looked: a tiny phantom whose reference video leaves out the calyx
//! query p01 spends the most time in (`raul synth --reference-skip`). The frames inside that
//! calyx can only be placed through the query's own links to frames the reference localized
//! (DESIGN.md §4): RAUL must place every one of them that plain SfM on the query reconstructs,
//! accurately, and keep at least what plain SfM keeps on every query, by one inlier rule.

mod common;

use raul::colmap::model::Reconstruction;
use raul::config::PhantomConfig;
use raul::pipeline::localize::{self, LocalizeRequest, QueryPaths};
use raul::pipeline::{baseline, reference, Progress};
use raul::trajectory::Trajectory;
use raul::video::FrameSet;
use raul::workspace::Workspace;

#[test]
fn frames_where_the_reference_never_looked_are_placed_through_the_query() {
    let (dir, skip) = common::tiny_skip_phantom();
    let config = PhantomConfig::load(&dir.join("phantom.toml")).unwrap();
    let ws = Workspace::new(&config.phantom.workspace);
    let colmap = common::colmap();
    let none = Progress::none();
    reference::run(&config, &ws, &colmap, false, &none).unwrap();

    // The reference really left the calyx out.
    let in_ref = common::calyx_of_frames(&dir, "reference")
        .iter()
        .filter(|(_, s)| *s == Some(skip))
        .count();
    assert_eq!(in_ref, 0, "reference frames inside calyx {skip}");

    let before = common::dir_digest(&ws.reference_dir());
    let rule = config.localization_min_inliers() as usize;
    let sim = common::model_to_ct_truth_of(&config, &dir);
    for q in ["p01", "p02"] {
        let req = LocalizeRequest::from_config(&config, q);
        let s = localize::run(&config, &ws, &colmap, &req, true, &none)
            .unwrap_or_else(|e| panic!("localize {q}: {e}"));
        baseline::run(&config, &ws, &colmap, q, false, &none).unwrap();
        let sfm = Trajectory::read_csv(&baseline::trajectory_csv(&ws, q)).unwrap();
        let sfm_kept = sfm
            .frames
            .iter()
            .filter(|f| f.localization.is_some_and(|l| l.inliers >= rule))
            .count();
        println!(
            "{q}: RAUL {}/{} ({} initial, {} rotation-refined, {} indirect, {} mapped), plain SfM {sfm_kept} (rule: {rule} inliers)",
            s.localized, s.frames, s.initial, s.rotation_refined, s.indirect, s.mapped
        );
        assert!(
            s.localized >= sfm_kept,
            "{q}: RAUL keeps {} frames, plain SfM {sfm_kept}",
            s.localized
        );
        // Not only more: every frame of every model plain SfM made (its largest and the
        // others), under the same rule.
        let path = QueryPaths::new(&ws, &config, &req).trajectory_csv();
        let raul: std::collections::BTreeSet<String> = Trajectory::read_csv(&path)
            .unwrap()
            .frames
            .into_iter()
            .filter(|f| f.localized())
            .map(|f| f.frame)
            .collect();
        let all = baseline::frames_in_any_model(&ws, q, rule).unwrap();
        let missed: Vec<&String> = all.difference(&raul).collect();
        println!(
            "{q}: plain SfM holds {} frames in all its models; RAUL misses {}",
            all.len(),
            missed.len()
        );
        assert!(
            missed.is_empty(),
            "{q}: plain SfM's frames RAUL misses: {missed:?}"
        );

        // The trajectory with its routes and quality columns reads back to the same bytes.
        let path = QueryPaths::new(&ws, &config, &req).trajectory_csv();
        let traj = Trajectory::read_csv(&path).unwrap();
        let copy = common::scratch(&format!("unseen_roundtrip_{q}")).join("trajectory.csv");
        traj.write_csv(&copy).unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), std::fs::read(&copy).unwrap());
        assert_eq!(Trajectory::read_csv(&copy).unwrap(), traj);

        if q != "p01" {
            continue;
        }
        // Inside the skipped calyx: every frame plain SfM has, RAUL has, within 1 mm of the
        // truth in CT (through the reference's truth similarity).
        let model = Reconstruction::read(&QueryPaths::new(&ws, &config, &req).model()).unwrap();
        let set = FrameSet::load(&ws.frames_dir(q)).unwrap();
        let truth = common::truth_poses(&dir, q);
        let calyx = common::calyx_of_frames(&dir, q);
        let (mut checked, mut through_query) = (0, 0);
        for (f, (tf, row)) in set.frames.iter().zip(traj.frames.iter().zip(&sfm.frames)) {
            assert_eq!(f.name, tf.frame);
            let inside = calyx
                .iter()
                .any(|(t, s)| *s == Some(skip) && (t - f.t_s).abs() < 1e-3);
            if !inside || row.localization.is_none_or(|l| l.inliers < rule) {
                continue;
            }
            let l = tf.localization.unwrap_or_else(|| {
                panic!(
                    "frame {} in calyx {skip}: plain SfM has it, RAUL not",
                    f.name
                )
            });
            let im = model.image_by_name(&set.colmap_name(f)).unwrap();
            let err = (sim.apply(&im.center()) - common::truth_at(&truth, f.t_s)).norm();
            println!(
                "  {} t={:.1} s: {} ({} inliers, {:.2} px, {:.1} s from a reference-placed frame), error {err:.3} mm",
                f.name,
                f.t_s,
                l.stage.as_str(),
                l.inliers,
                l.quality.reprojection_error_px.unwrap(),
                l.quality.anchor_gap_s.unwrap()
            );
            assert!(err < 1.0, "frame {}: {err} mm from the truth", f.name);
            checked += 1;
            through_query += usize::from(!l.stage.is_reference_anchored());
        }
        assert!(
            checked >= 3,
            "plain SfM reconstructs only {checked} frames of calyx {skip}"
        );
        assert!(
            through_query > 0,
            "no frame in the unseen calyx was placed through the query's own links"
        );
    }
    assert_eq!(
        common::dir_digest(&ws.reference_dir()),
        before,
        "localization left the reference bit-for-bit unchanged"
    );
}
