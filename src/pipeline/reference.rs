//! Stage 1.1: the reference reconstruction (paper §Stage 1.1). The same structure-from-motion
//! also serves the plain-SfM baseline on a query video alone (`baseline.rs`).
//!
//! frames → SIFT (COLMAP) → pairs (temporal window + retrieval) → matching (Rust) →
//! verification (`matches_importer --match_type pairs`) → `mapper` → the largest model.
//! Each step is a stage with its own record, so a failed mapper keeps the features and
//! matches for the next try.

use rayon::prelude::*;
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::atomic::{
    fresh_temp_dir, read_json, replace_dir, temp_path_for, write_atomic, write_json_atomic,
};
use crate::colmap::database::{Database, Descriptors, ImageId};
use crate::colmap::model::Reconstruction;
use crate::colmap::runner::{Colmap, ColmapCommand, ColmapProgress};
use crate::config::{Extractor, PhantomConfig, Verifier};
use crate::error::{io_err, Error, Result};
use crate::features::extract::{self, CameraSource, ExtractionSummary};
use crate::features::matching::{match_pairs, DescriptorMatrix};
use crate::features::retrieval::{Index, Vocabulary, VocabularyOptions};
use crate::features::verify::{verify_pairs, VerifyOptions, VerifySummary};
use crate::pipeline::{frames, Progress};
use crate::video::FrameSet;
use crate::workspace::Workspace;

/// Where one structure-from-motion run keeps its artifacts.
#[derive(Debug, Clone)]
pub struct SfmPaths {
    pub dir: PathBuf,
}

impl SfmPaths {
    pub fn features_db(&self) -> PathBuf {
        self.dir.join("features.db")
    }
    pub fn features_json(&self) -> PathBuf {
        self.dir.join("features.json")
    }
    pub fn database(&self) -> PathBuf {
        self.dir.join("database.db")
    }
    pub fn vocabulary(&self) -> PathBuf {
        self.dir.join("vocabulary.bin")
    }
    pub fn pairs(&self) -> PathBuf {
        self.dir.join("pairs.txt")
    }
    pub fn matches_json(&self) -> PathBuf {
        self.dir.join("matches.json")
    }
    pub fn model(&self) -> PathBuf {
        self.dir.join("model")
    }
    /// The mapper's other models, largest first: `other_models/1/`, `other_models/2/`, …
    /// (the query's own sub-models, for bridging; empty when the mapper made one model).
    pub fn other_models(&self) -> PathBuf {
        self.dir.join("other_models")
    }
    /// Every model in `other_models/`, in the order written (largest first).
    pub fn read_other_models(&self) -> Result<Vec<Reconstruction>> {
        let mut out = Vec::new();
        for k in 1.. {
            let dir = self.other_models().join(k.to_string());
            if !dir.join("images.bin").is_file() {
                break;
            }
            out.push(Reconstruction::read(&dir)?);
        }
        Ok(out)
    }
    pub fn summary(&self) -> PathBuf {
        self.dir.join("summary.json")
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MatchingSummary {
    pub pairs: usize,
    pub temporal_pairs: usize,
    pub retrieval_pairs: usize,
    /// Pairs with at least `min_num_matches` raw matches (written and verified).
    pub matched_pairs: usize,
    pub mean_raw_matches: f64,
    /// Pairs COLMAP's verification kept (at least `min_num_inliers` inliers).
    pub verified_pairs: usize,
    pub seconds_vocabulary: f64,
    pub seconds_retrieval: f64,
    pub seconds_matching: f64,
    pub seconds_verification: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SfmSummary {
    pub video_id: String,
    pub frames: usize,
    pub registered: usize,
    pub registered_pct: f64,
    pub points: usize,
    pub mean_track_length: f64,
    pub mean_reprojection_error_px: f64,
    /// Registered frames of the models that were not kept, largest first.
    pub other_models: Vec<usize>,
    pub mean_keypoints: f64,
    pub pairs: usize,
    pub verified_pairs: usize,
    pub seconds: StageSeconds,
    /// Reused: the stage was up to date, nothing was recomputed in this run.
    #[serde(default)]
    pub up_to_date: bool,
    /// When it was computed (seconds since 1970).
    #[serde(default)]
    pub computed_unix_s: u64,
}

/// Seconds per step (0 for steps skipped because they were up to date).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct StageSeconds {
    pub extraction: f64,
    pub vocabulary: f64,
    pub retrieval: f64,
    pub matching: f64,
    pub verification: f64,
    pub mapping: f64,
}

/// `raul reference`: reconstruct the reference video.
pub fn run(
    config: &PhantomConfig,
    ws: &Workspace,
    colmap: &Colmap,
    force: bool,
    progress: &Progress,
) -> Result<SfmSummary> {
    run_notifying(config, ws, colmap, force, progress, &mut || {})
}

/// [`run`], calling `database_ready` once the reference database (features, matches) is
/// final and the mapper is about to start (not at all when the model is up to date): what
/// needs only the database may go ahead while the mapper runs.
pub fn run_notifying(
    config: &PhantomConfig,
    ws: &Workspace,
    colmap: &Colmap,
    force: bool,
    progress: &Progress,
    database_ready: &mut dyn FnMut(),
) -> Result<SfmSummary> {
    let (set, _) = frames::run(
        config,
        ws,
        crate::config::REFERENCE_ID,
        false,
        &mut |d, t| progress.update("frames", d, t),
    )?;
    let paths = SfmPaths {
        dir: ws.reference_dir(),
    };
    reconstruct(
        config,
        ws,
        colmap,
        &set,
        &paths,
        force,
        progress,
        database_ready,
    )
}

/// Structure from motion of one video's frames into `paths`; `database_ready` is called
/// before the mapper starts (see [`run_notifying`]).
#[allow(clippy::too_many_arguments)]
pub fn reconstruct(
    config: &PhantomConfig,
    ws: &Workspace,
    colmap: &Colmap,
    set: &FrameSet,
    paths: &SfmPaths,
    force: bool,
    progress: &Progress,
    database_ready: &mut dyn FnMut(),
) -> Result<SfmSummary> {
    std::fs::create_dir_all(&paths.dir).map_err(io_err(&paths.dir))?;
    let stage_name = |step: &str| {
        let rel = paths.dir.strip_prefix(ws.root()).unwrap_or(&paths.dir);
        format!("{}/{step}", rel.display())
    };
    let mut seconds = StageSeconds::default();

    // --- features ---
    let frames_dir = ws.frames_dir(&set.video_id);
    let stage = ws.stage(
        &stage_name("features"),
        &[&frames_dir],
        &(config.features_key(), &set.camera, config.camera.calibrated),
    )?;
    let features: ExtractionSummary = if !force && stage.is_done() {
        read_json(&paths.features_json())?
    } else {
        stage.invalidate()?;
        let tmp = temp_path_for(&paths.features_db());
        let _ = std::fs::remove_file(&tmp);
        colmap.create_database(&tmp)?;
        let ex = config.extraction();
        let summary = extract::extract(
            colmap,
            &tmp,
            &ws.frames_root(),
            set,
            ex,
            CameraSource::New {
                camera: &set.camera,
                calibrated: config.camera.calibrated,
            },
            &mut |d, t| progress.update(ex.label(), d, t),
        )?;
        std::fs::rename(&tmp, paths.features_db()).map_err(io_err(paths.features_db()))?;
        write_json_atomic(&paths.features_json(), &summary)?;
        stage.finish(&[&paths.features_db(), &paths.features_json()])?;
        summary
    };
    seconds.extraction = features.seconds;
    tracing::info!(video = %set.video_id, mean_keypoints = features.mean_keypoints, "features");
    if features.mean_keypoints < 20.0 {
        return Err(Error::input(
            &set.source,
            does_not_reconstruct(set, &features, 0, 0),
        ));
    }

    // --- pairs, matching, verification ---
    let stage = ws.stage(
        &stage_name("matches"),
        &[&paths.features_db()],
        // Only the options the reference uses (`top_k` and `query_*` are for queries).
        &(
            config.retrieval.temporal_window,
            config.retrieval.vocabulary_size,
            config.retrieval.top_k_same_video,
            config.matching_key(),
        ),
    )?;
    let matching: MatchingSummary = if !force && stage.is_done() {
        read_json(&paths.matches_json())?
    } else {
        stage.invalidate()?;
        let m = match_and_verify(config, colmap, set, paths, progress)?;
        write_json_atomic(&paths.matches_json(), &m)?;
        stage.finish(&[
            &paths.database(),
            &paths.vocabulary(),
            &paths.pairs(),
            &paths.matches_json(),
        ])?;
        m
    };
    seconds.vocabulary = matching.seconds_vocabulary;
    seconds.retrieval = matching.seconds_retrieval;
    seconds.matching = matching.seconds_matching;
    seconds.verification = matching.seconds_verification;

    // --- mapping ---
    let stage = model_stage(config, ws, &stage_name("model"), paths)?;
    if !force && stage.is_done() {
        if let Ok(s) = read_json::<SfmSummary>(&paths.summary()) {
            return Ok(SfmSummary {
                up_to_date: true,
                ..s
            });
        }
    }
    stage.invalidate()?;
    database_ready();
    let started = Instant::now();
    let (model, others) = map(
        config, colmap, ws, set, paths, &features, &matching, progress,
    )?;
    seconds.mapping = started.elapsed().as_secs_f64();

    let tmp_model = fresh_temp_dir(&paths.model())?;
    model.write_bin(&tmp_model)?;
    let tmp_others = fresh_temp_dir(&paths.other_models())?;
    for (k, m) in others.iter().enumerate() {
        m.write_bin(&tmp_others.join((k + 1).to_string()))?;
    }
    replace_dir(&tmp_model, &paths.model())?;
    replace_dir(&tmp_others, &paths.other_models())?;
    let others: Vec<usize> = others.iter().map(|m| m.images.len()).collect();

    let points = model.points3d.len();
    let observations: usize = model.points3d.values().map(|p| p.track.len()).sum();
    let summary = SfmSummary {
        video_id: set.video_id.clone(),
        frames: set.frames.len(),
        registered: model.images.len(),
        registered_pct: 100.0 * model.images.len() as f64 / set.frames.len().max(1) as f64,
        points,
        mean_track_length: observations as f64 / points.max(1) as f64,
        mean_reprojection_error_px: model.points3d.values().map(|p| p.error).sum::<f64>()
            / points.max(1) as f64,
        other_models: others,
        mean_keypoints: features.mean_keypoints,
        pairs: matching.pairs,
        verified_pairs: matching.verified_pairs,
        seconds,
        up_to_date: false,
        computed_unix_s: crate::workspace::now_unix_s(),
    };
    write_json_atomic(&paths.summary(), &summary)?;
    stage.finish(&[&paths.model(), &paths.other_models(), &paths.summary()])?;
    Ok(summary)
}

fn model_stage(
    config: &PhantomConfig,
    ws: &Workspace,
    name: &str,
    paths: &SfmPaths,
) -> Result<crate::workspace::Stage> {
    ws.stage(
        name,
        &[&paths.database()],
        &(
            config.camera.calibrated,
            config.matching.min_num_inliers,
            &config.mapping,
        ),
    )
}

/// Whether the reference model is mapped and current (its database as recorded, the
/// config's mapping options; the features and matches before it are not re-checked) with its
/// summary: what queries are localized against.
pub fn current(config: &PhantomConfig, ws: &Workspace) -> Result<bool> {
    let paths = SfmPaths {
        dir: ws.reference_dir(),
    };
    Ok(paths.database().is_file()
        && paths.summary().is_file()
        && model_stage(config, ws, "reference/model", &paths)?.is_done())
}

/// Frame pairs: each frame with the next `window` frames, plus its `top_k` most similar frames
/// outside that window. Returned sorted, smaller index first, without duplicates.
pub fn frame_pairs(
    words: &[Vec<u32>],
    index: &Index,
    window: usize,
    top_k: usize,
) -> (Vec<(usize, usize)>, usize) {
    let n = words.len();
    let mut set = BTreeSet::new();
    for i in 0..n {
        for j in i + 1..(i + 1 + window).min(n) {
            set.insert((i, j));
        }
    }
    let temporal = set.len();
    for (i, w) in words.iter().enumerate() {
        for (j, _) in index.top_k(w, top_k, |j| j.abs_diff(i) <= window) {
            set.insert((i.min(j), i.max(j)));
        }
    }
    (set.into_iter().collect(), temporal)
}

fn match_and_verify(
    config: &PhantomConfig,
    colmap: &Colmap,
    set: &FrameSet,
    paths: &SfmPaths,
    progress: &Progress,
) -> Result<MatchingSummary> {
    let tmp_db = temp_path_for(&paths.database());
    let _ = std::fs::remove_file(&tmp_db);
    std::fs::copy(paths.features_db(), &tmp_db).map_err(io_err(&tmp_db))?;
    let mut db = Database::open(&tmp_db)?;

    let names: Vec<String> = set.frames.iter().map(|f| set.colmap_name(f)).collect();
    let (ids, descriptors) = load_descriptors(&db, &names, config.features.extractor)?;

    let t = Instant::now();
    progress.update("vocabulary", 0, 1);
    let vocabulary = Vocabulary::train(
        &descriptors,
        &VocabularyOptions {
            num_words: config.retrieval.vocabulary_size,
            ..Default::default()
        },
    )?;
    vocabulary.save(&paths.vocabulary())?;
    let seconds_vocabulary = t.elapsed().as_secs_f64();

    let t = Instant::now();
    let words: Vec<Vec<u32>> = vocabulary.words_of_all(&descriptors);
    let index = Index::build(vocabulary.num_words(), &words);
    let (pairs, temporal_pairs) = frame_pairs(
        &words,
        &index,
        config.retrieval.temporal_window as usize,
        config.retrieval.top_k_same_video as usize,
    );
    let seconds_retrieval = t.elapsed().as_secs_f64();

    let t = Instant::now();
    let opts = config.match_options();
    let total = pairs.len() as u64;
    let all = match_pairs(&descriptors, &pairs, &opts, &|d| {
        progress.update("matching", d, total)
    });
    let min = config.matching.min_num_matches as usize;
    let mut pair_lines = String::new();
    let mut matched = 0usize;
    let mut raw = 0usize;
    db.transaction(|db| {
        for (&(i, j), m) in pairs.iter().zip(&all) {
            if m.len() < min {
                continue;
            }
            db.write_matches(ids[i], ids[j], m)?;
            pair_lines += &format!("{} {}\n", names[i], names[j]);
            matched += 1;
            raw += m.len();
        }
        Ok(())
    })?;
    drop(db);
    write_atomic(&paths.pairs(), pair_lines.as_bytes())?;
    let seconds_matching = t.elapsed().as_secs_f64();

    let t = Instant::now();
    verify(colmap, &tmp_db, &paths.pairs(), config, progress)?;
    let verified_pairs = Database::open(&tmp_db)?.two_view_geometries()?.len();
    let seconds_verification = t.elapsed().as_secs_f64();
    std::fs::rename(&tmp_db, paths.database()).map_err(io_err(paths.database()))?;

    Ok(MatchingSummary {
        pairs: pairs.len(),
        temporal_pairs,
        retrieval_pairs: pairs.len() - temporal_pairs,
        matched_pairs: matched,
        mean_raw_matches: raw as f64 / matched.max(1) as f64,
        verified_pairs,
        seconds_vocabulary,
        seconds_retrieval,
        seconds_matching,
        seconds_verification,
    })
}

/// Image ids and descriptors of `names` (in that order).
pub fn load_descriptors(
    db: &Database,
    names: &[String],
    extractor: Extractor,
) -> Result<(Vec<ImageId>, Vec<DescriptorMatrix>)> {
    let mut ids = Vec::with_capacity(names.len());
    let mut raw = Vec::with_capacity(names.len());
    for n in names {
        let id = db
            .image_id(n)?
            .ok_or_else(|| Error::artifact(db.path(), format!("{n} is not in the database")))?;
        let d = db.read_descriptors(id)?.unwrap_or(Descriptors {
            dim: 128,
            data: Vec::new(),
        });
        ids.push(id);
        raw.push(d);
    }
    // The database reads one at a time; the conversion on every core.
    let descriptors = raw
        .par_iter()
        .map(|d| DescriptorMatrix::from_stored(d, extractor))
        .collect();
    Ok((ids, descriptors))
}

/// Geometric verification of the raw matches of `pairs` (a pair list file: two image names
/// per line) by RAUL or COLMAP (`matching.verifier`); the pairs have matches but no geometry
/// yet, and are not matched again.
pub fn verify(
    colmap: &Colmap,
    database: &Path,
    pairs: &Path,
    config: &PhantomConfig,
    progress: &Progress,
) -> Result<()> {
    match config.matching.verifier {
        Verifier::Raul => verify_in_rust(database, pairs, config, progress).map(|_| ()),
        Verifier::Colmap => verify_by_colmap(colmap, database, pairs, config, progress),
    }
}

/// `features::verify` on the pairs (names, one pair per line) of a pair list.
pub fn verify_in_rust(
    database: &Path,
    pairs: &Path,
    config: &PhantomConfig,
    progress: &Progress,
) -> Result<VerifySummary> {
    let text = std::fs::read_to_string(pairs).map_err(io_err(pairs))?;
    let mut db = Database::open(database)?;
    let ids: std::collections::HashMap<String, ImageId> = db
        .images()?
        .into_iter()
        .map(|i| (i.name, i.image_id))
        .collect();
    let mut list = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut it = line.split_whitespace();
        let (Some(a), Some(b)) = (it.next(), it.next()) else {
            return Err(Error::artifact(
                pairs,
                format!("line {}: expected two image names", n + 1),
            ));
        };
        let id = |name: &str| {
            ids.get(name).copied().ok_or_else(|| {
                Error::artifact(
                    pairs,
                    format!("line {}: {name} is not in the database", n + 1),
                )
            })
        };
        list.push((id(a)?, id(b)?));
    }
    let m = &config.matching;
    let opts = VerifyOptions {
        max_error_px: m.max_error_px,
        min_num_inliers: m.min_num_inliers as usize,
        max_num_trials: m.max_num_trials as usize,
        min_inlier_ratio: m.min_inlier_ratio,
        confidence: 0.999,
    };
    verify_pairs(&mut db, &list, &opts, &|done, total| {
        progress.update("verification", done, total)
    })
}

/// `colmap matches_importer` on the pair list (see `matching.verification_jobs`).
pub fn verify_by_colmap(
    colmap: &Colmap,
    database: &Path,
    pairs: &Path,
    config: &PhantomConfig,
    progress: &Progress,
) -> Result<()> {
    let m = &config.matching;
    let importer = |db: &Path, list: &Path| {
        ColmapCommand::new("matches_importer")
            .path("database_path", db)
            .path("match_list_path", list)
            .opt("match_type", "pairs")
            .opt("SiftMatching.max_error", m.max_error_px.to_string())
            .opt("SiftMatching.max_num_trials", m.max_num_trials.to_string())
            .opt(
                "SiftMatching.min_inlier_ratio",
                m.min_inlier_ratio.to_string(),
            )
            .opt(
                "SiftMatching.min_num_inliers",
                m.min_num_inliers.to_string(),
            )
            .opt("SiftMatching.num_threads", "1")
    };
    let text = std::fs::read_to_string(pairs).map_err(io_err(pairs))?;
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    let jobs = (m.verification_jobs.max(1) as usize).min(lines.len().max(1));
    if jobs == 1 {
        colmap.run(&importer(database, pairs), &mut |p| {
            if let ColmapProgress::Matching { done, total } = p {
                progress.update("verification", done, total)
            }
        })?;
        return Ok(());
    }

    // Fixed parts of the list, each verified by a single-threaded COLMAP on its own copy of
    // the database, side by side; then their geometries are copied back.
    let dir = database.with_extension("verify.tmp");
    if dir.exists() {
        std::fs::remove_dir_all(&dir).map_err(io_err(&dir))?;
    }
    std::fs::create_dir_all(&dir).map_err(io_err(&dir))?;
    let mut parts = Vec::new();
    for k in 0..jobs {
        let chunk = &lines[k * lines.len() / jobs..(k + 1) * lines.len() / jobs];
        let db = dir.join(format!("part{k}.db"));
        std::fs::copy(database, &db).map_err(io_err(&db))?;
        let list = dir.join(format!("part{k}.txt"));
        write_atomic(&list, (chunk.join("\n") + "\n").as_bytes())?;
        parts.push((db, list, chunk));
    }
    let total = lines.len() as u64;
    let done: Vec<std::sync::atomic::AtomicU64> = (0..jobs)
        .map(|_| std::sync::atomic::AtomicU64::new(0))
        .collect();
    let results: Vec<Result<()>> = std::thread::scope(|s| {
        let handles: Vec<_> = parts
            .iter()
            .enumerate()
            .map(|(k, (db, list, _))| {
                let done = &done;
                let cmd = importer(db, list);
                s.spawn(move || {
                    colmap
                        .run(&cmd, &mut |p| {
                            if let ColmapProgress::Matching { done: d, .. } = p {
                                done[k].store(d, std::sync::atomic::Ordering::Relaxed);
                                let sum: u64 = done
                                    .iter()
                                    .map(|x| x.load(std::sync::atomic::Ordering::Relaxed))
                                    .sum();
                                progress.update("verification", sum.min(total), total)
                            }
                        })
                        .map(|_| ())
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(Error::Internal("verification thread panicked".into())))
            })
            .collect()
    });
    for r in results {
        r?;
    }
    let mut main = Database::open(database)?;
    for (db, _, chunk) in &parts {
        let mut ids = Vec::with_capacity(chunk.len());
        for line in chunk.iter() {
            let mut it = line.split_whitespace();
            let (Some(a), Some(b)) = (it.next(), it.next()) else {
                return Err(Error::artifact(pairs, format!("not a pair line: {line:?}")));
            };
            let id = |n: &str| {
                main.image_id(n)?
                    .ok_or_else(|| Error::artifact(pairs, format!("{n} is not in the database")))
            };
            ids.push(crate::colmap::database::pair_id(id(a)?, id(b)?));
        }
        main.copy_two_view_geometries_from(db, &ids)?;
    }
    drop(main);
    std::fs::remove_dir_all(&dir).map_err(io_err(&dir))?;
    Ok(())
}

/// The mapper options that keep a calibrated camera fixed.
pub fn mapper_intrinsics_args(mut cmd: ColmapCommand, calibrated: bool) -> ColmapCommand {
    if calibrated {
        cmd = cmd
            .opt("Mapper.ba_refine_focal_length", "0")
            .opt("Mapper.ba_refine_principal_point", "0")
            .opt("Mapper.ba_refine_extra_params", "0");
    }
    cmd
}

/// What failed and what to try, for a video that does not reconstruct.
fn does_not_reconstruct(
    set: &FrameSet,
    features: &ExtractionSummary,
    verified: usize,
    pairs: usize,
) -> String {
    format!(
        "the {} video does not reconstruct: {:.0} SIFT keypoints per frame (min {}), {verified} of {pairs} pairs verified. \
         Try a lower [sift] peak_threshold (e.g. 0.001), check the FOV mask (frames/{}/fov_mask.png) and the camera intrinsics. \
         Frames and features are kept.",
        set.video_id, features.mean_keypoints, features.min_keypoints, set.video_id
    )
}

/// `colmap mapper` with the phantom's `[mapping]` options and fixed intrinsics when calibrated
/// (the reference, the baseline and the benchmark's exhaustive-matching comparison all map alike).
pub fn mapper_command(
    config: &PhantomConfig,
    database: &Path,
    image_path: &Path,
    output: &Path,
) -> ColmapCommand {
    let m = &config.mapping;
    mapper_intrinsics_args(
        ColmapCommand::new("mapper")
            .path("database_path", database)
            .path("image_path", image_path)
            .path("output_path", output)
            .opt(
                "Mapper.min_num_matches",
                config.matching.min_num_inliers.to_string(),
            )
            .opt(
                "Mapper.init_min_tri_angle",
                m.init_min_tri_angle_deg.to_string(),
            )
            .opt(
                "Mapper.abs_pose_min_num_inliers",
                m.abs_pose_min_num_inliers.to_string(),
            )
            .opt("Mapper.min_model_size", m.min_model_size.to_string())
            .opt(
                "Mapper.ba_local_num_images",
                m.ba_local_num_images.to_string(),
            )
            .opt(
                "Mapper.ba_local_max_refinements",
                m.ba_local_max_refinements.to_string(),
            )
            .opt(
                "Mapper.ba_global_images_ratio",
                m.ba_global_ratio.to_string(),
            )
            .opt(
                "Mapper.ba_global_points_ratio",
                m.ba_global_ratio.to_string(),
            )
            .opt("Mapper.num_threads", "-1"),
        config.camera.calibrated,
    )
}

#[allow(clippy::too_many_arguments)]
fn map(
    config: &PhantomConfig,
    colmap: &Colmap,
    ws: &Workspace,
    set: &FrameSet,
    paths: &SfmPaths,
    features: &ExtractionSummary,
    matching: &MatchingSummary,
    progress: &Progress,
) -> Result<(Reconstruction, Vec<Reconstruction>)> {
    let sparse = fresh_temp_dir(&paths.dir.join("sparse"))?;
    let total = set.frames.len() as u64;
    // COLMAP writes to every database it opens (schema version, journal), so the mapper gets
    // a copy: the database stays the bytes the next stages' records were computed from.
    let db_copy = sparse.join("mapper.db");
    std::fs::copy(paths.database(), &db_copy).map_err(io_err(&db_copy))?;
    let out = sparse.join("models");
    std::fs::create_dir_all(&out).map_err(io_err(&out))?;
    let cmd = mapper_command(config, &db_copy, &ws.frames_root(), &out);
    let result = colmap.run(&cmd, &mut |p| {
        if let ColmapProgress::RegisteringImage { num_registered, .. } = p {
            progress.update("mapping", num_registered.min(total), total)
        }
    });
    let hint = || does_not_reconstruct(set, features, matching.verified_pairs, matching.pairs);
    if let Err(e) = result {
        let _ = std::fs::remove_dir_all(&sparse);
        let text = e.to_string();
        if matches!(e, Error::Tool(_))
            && (text.contains("No images with matches")
                || text.contains("failed to create sparse model"))
        {
            return Err(Error::input(&set.source, hint()));
        }
        return Err(e);
    }
    let mut models = Vec::new();
    for entry in std::fs::read_dir(&out).map_err(io_err(&out))?.flatten() {
        if entry.path().join("images.bin").is_file() {
            models.push(Reconstruction::read(&entry.path())?);
        }
    }
    let _ = std::fs::remove_dir_all(&sparse);
    models.sort_by_key(|m| std::cmp::Reverse(m.images.len()));
    if models.is_empty() {
        return Err(Error::input(&set.source, hint()));
    }
    let best = models.remove(0);
    if !models.is_empty() {
        let others: Vec<usize> = models.iter().map(|m| m.images.len()).collect();
        tracing::warn!(video = %set.video_id, kept = best.images.len(), others = ?others, "the mapper made several models; the largest is the model, the others are kept in other_models/");
    }
    Ok((best, models))
}

/// RAUL's and COLMAP's verification of the same raw matches, one after the other: each gets a
/// copy of `database` (in `scratch`) with its two-view geometries removed and the pair list
/// `pairs`. Returns (COLMAP seconds, RAUL seconds, agreement with COLMAP as `a`). For
/// benchmarks; the copies are removed.
pub fn compare_verifiers(
    colmap: &Colmap,
    database: &Path,
    pairs: &Path,
    config: &PhantomConfig,
    scratch: &Path,
) -> Result<(f64, f64, crate::features::verify::Agreement)> {
    std::fs::create_dir_all(scratch).map_err(io_err(scratch))?;
    let mut seconds = Vec::new();
    let mut dbs = Vec::new();
    for verifier in [Verifier::Colmap, Verifier::Raul] {
        let db_path = scratch.join(format!("verify-{verifier:?}.db"));
        std::fs::copy(database, &db_path).map_err(io_err(&db_path))?;
        Database::open(&db_path)?.delete_all_two_view_geometries()?;
        let mut c = config.clone();
        c.matching.verifier = verifier;
        let t = Instant::now();
        verify(colmap, &db_path, pairs, &c, &Progress::none())?;
        seconds.push(t.elapsed().as_secs_f64());
        dbs.push(db_path);
    }
    let a =
        crate::features::verify::agreement(&Database::open(&dbs[0])?, &Database::open(&dbs[1])?)?;
    for d in &dbs {
        let _ = std::fs::remove_file(d);
    }
    Ok((seconds[0], seconds[1], a))
}
