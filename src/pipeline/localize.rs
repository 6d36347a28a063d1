//! Stages 1.2 and 2 and the localization of a query video against the fixed reference
//! (paper §Stage 1.2, §Stage 2, §Exploration Localization; DESIGN.md §4).
//!
//! The query's frames go into a copy of the reference database with the reference camera;
//! pairs query↔query (temporal window + retrieval) and query↔reference (retrieval) are matched
//! in Rust and verified by COLMAP. Frames with too few verified matches to the reference get
//! rotated copies whose keypoints are appended to the frame (Stage 2). COLMAP then registers
//! the frames into the reference model without moving it, and the reference poses are checked.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::atomic::{read_json, replace_dir, write_atomic, write_json_atomic};
use crate::colmap::database::{Database, Descriptors, ImageId, Keypoints};
use crate::colmap::model::Reconstruction;
use crate::colmap::runner::{Colmap, ColmapCommand, ColmapProgress};
use crate::colmap::triangulate::{
    supports, triangulate_images, Correspondences, TriangulationOptions,
};
use crate::config::{
    Extractor, LocalizationStrategy, PhantomConfig, QueryFirstOctave, Triangulator, REFERENCE_ID,
};
use crate::error::{io_err, Error, Result};
use crate::features::extract::{self, CameraSource, ExtractionSummary};
use crate::features::matching::{match_descriptors, match_pairs, DescriptorMatrix};
use crate::features::retrieval::{Index, Vocabulary};
use crate::features::rotate::Rotation;
use crate::pipeline::reference::{
    frame_pairs, load_descriptors, mapper_intrinsics_args, verify, SfmPaths,
};
use crate::pipeline::{frames, Progress};
use crate::trajectory::{LocalizationStage, Localized, Quality, Trajectory, TrajectoryFrame};
use crate::video::FrameSet;
use crate::workspace::Workspace;

/// What to run for one query.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LocalizeRequest {
    pub query_id: String,
    pub rotation_refinement: bool,
    pub strategy: LocalizationStrategy,
}

impl LocalizeRequest {
    /// The request the config describes for `query_id`.
    pub fn from_config(config: &PhantomConfig, query_id: &str) -> Self {
        LocalizeRequest {
            query_id: query_id.to_string(),
            rotation_refinement: config.localization.rotation_refinement,
            strategy: config.localization.strategy,
        }
    }

    /// `None` for the configured run; otherwise the name of this ablation variant.
    pub fn variant(&self, config: &PhantomConfig) -> Option<String> {
        if *self == Self::from_config(config, &self.query_id) {
            return None;
        }
        let strategy = self.strategy.as_str();
        Some(format!(
            "{strategy}_{}",
            if self.rotation_refinement {
                "rotation"
            } else {
                "no_rotation"
            }
        ))
    }
}

/// Where one localization run's artifacts go: `queries/<id>/` for the configured run,
/// `queries/<id>/variants/<variant>/` for an ablation variant.
#[derive(Debug, Clone)]
pub struct QueryPaths {
    /// The run's own artifacts (model, trajectory, summary).
    pub dir: PathBuf,
    /// `queries/<id>/`: the stages the variants share.
    pub query_dir: PathBuf,
}

impl QueryPaths {
    pub fn new(ws: &Workspace, config: &PhantomConfig, req: &LocalizeRequest) -> Self {
        let base = ws.query_dir(&req.query_id);
        QueryPaths {
            dir: match req.variant(config) {
                None => base.clone(),
                Some(v) => base.join("variants").join(v),
            },
            query_dir: base,
        }
    }
    /// Stage 1.1's artifact folder (the query's features), shared by every variant.
    pub fn features_dir(&self) -> PathBuf {
        self.query_dir.join("features")
    }
    /// Stage 1.2's artifact folder, shared by every variant of the query.
    pub fn matched_dir(&self) -> PathBuf {
        self.query_dir.join("matched")
    }
    /// Stage 2's artifact folder, shared by the variants with rotation refinement.
    pub fn refined_dir(&self) -> PathBuf {
        self.query_dir.join("refined")
    }
    /// The database of Stage 1.2: the reference's, with the query's frames, matches and
    /// verified pairs.
    pub fn database(&self) -> PathBuf {
        self.matched_dir().join("database.db")
    }
    pub fn model(&self) -> PathBuf {
        self.dir.join("model")
    }
    pub fn trajectory_csv(&self) -> PathBuf {
        self.dir.join("trajectory.csv")
    }
    pub fn trajectory_tum(&self) -> PathBuf {
        self.dir.join("trajectory.tum")
    }
    pub fn summary(&self) -> PathBuf {
        self.dir.join("localization.json")
    }
    /// The pairs matched in Stage 1.2 (COLMAP's `name1 name2` format).
    pub fn pairs(&self) -> PathBuf {
        self.matched_dir().join("pairs.txt")
    }
}

/// How a query frame got its pose.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum How {
    /// Registered in the first round from its own matches to reference frames.
    Initial,
    /// Registered with keypoints of a rotated copy among its inliers.
    RotationRefined,
    /// Registered in a later round, through points triangulated from other query frames.
    Indirect,
    /// Placed by the mapper continuing from the registered frames (`extend`).
    Mapped,
}

impl How {
    pub fn as_str(self) -> &'static str {
        match self {
            How::Initial => "initial",
            How::RotationRefined => "rotation_refined",
            How::Indirect => "indirect",
            How::Mapped => "mapped",
        }
    }
}

impl From<How> for LocalizationStage {
    fn from(h: How) -> Self {
        match h {
            How::Initial => LocalizationStage::Initial,
            How::RotationRefined => LocalizationStage::RotationRefined,
            How::Indirect => LocalizationStage::Indirect,
            How::Mapped => LocalizationStage::Mapped,
        }
    }
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct LocalizeSeconds {
    pub extraction: f64,
    pub retrieval: f64,
    pub matching: f64,
    pub verification: f64,
    pub rotation_refinement: f64,
    pub localization: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LocalizeSummary {
    pub query_id: String,
    pub variant: Option<String>,
    pub strategy: LocalizationStrategy,
    pub rotation_refinement: bool,
    pub frames: usize,
    pub localized: usize,
    pub coverage_pct: f64,
    pub initial: usize,
    pub rotation_refined: usize,
    pub indirect: usize,
    /// Frames the mapper placed after the registration rounds (`extend`).
    #[serde(default)]
    pub mapped: usize,
    /// Frames COLMAP placed but RAUL left unlocalized: fewer inliers than the rule, or a mean
    /// reprojection error above `localization.max_reprojection_error_px`.
    #[serde(default)]
    pub untrusted: usize,
    /// The inlier rule applied (`PhantomConfig::localization_min_inliers`).
    #[serde(default)]
    pub min_num_inliers: u32,
    /// Query frames registered after each round (`register`), or once (`mapper`).
    pub registered_per_round: Vec<usize>,
    /// Frames that were given rotated copies.
    pub frames_with_rotated_copies: usize,
    /// The SIFT first octave of the query's frames (`[sift] query_first_octave`, decided).
    #[serde(default)]
    pub sift_first_octave: Option<i32>,
    pub pairs_query_query: usize,
    pub pairs_query_reference: usize,
    pub verified_pairs: usize,
    /// Largest change of a reference camera centre, relative to the reference's extent.
    pub reference_max_center_change: f64,
    pub seconds: LocalizeSeconds,
    pub seconds_per_frame: f64,
    /// Reused: every stage was up to date, nothing was recomputed in this run.
    #[serde(default)]
    pub up_to_date: bool,
    /// When it was computed (seconds since 1970).
    #[serde(default)]
    pub computed_unix_s: u64,
}

/// The bundle-adjustment schedule of the mapper that continues from fixed frames (see
/// `mapper_fixed`); part of the placement's stage record, so a change redoes placements.
const MAPPER_SCHEDULE: &str = "global-ba-once-at-the-end/1x10";

/// What every localization stage of one query shares (hloc's `conf, paths`): the config, the
/// workspace, the tools, the reference and the two frame sets.
struct Ctx<'a> {
    config: &'a PhantomConfig,
    ws: &'a Workspace,
    colmap: &'a Colmap,
    progress: &'a Progress,
    query_id: &'a str,
    reference: SfmPaths,
    ref_set: FrameSet,
    set: FrameSet,
    /// The reference frames' descriptors and visual words, loaded once for the stages that
    /// run in this process (Stage 1.2 and Stage 2 both match against them).
    ref_features: std::cell::RefCell<Option<std::rc::Rc<RefFeatures>>>,
}

/// The reference frames of the model (by name), their image ids, descriptors and visual words,
/// the vocabulary and the retrieval index over them.
struct RefFeatures {
    names: Vec<String>,
    ids: Vec<ImageId>,
    desc: Vec<DescriptorMatrix>,
    vocabulary: Vocabulary,
    index: Index,
}

impl<'a> Ctx<'a> {
    fn new(
        config: &'a PhantomConfig,
        ws: &'a Workspace,
        colmap: &'a Colmap,
        progress: &'a Progress,
        query_id: &'a str,
        ref_set: FrameSet,
        set: FrameSet,
    ) -> Self {
        Ctx {
            config,
            ws,
            colmap,
            progress,
            query_id,
            reference: SfmPaths {
                dir: ws.reference_dir(),
            },
            ref_set,
            set,
            ref_features: Default::default(),
        }
    }
}

impl Ctx<'_> {
    /// [`RefFeatures`] of `names`, read from `db` (a copy of the reference database, so the
    /// ids and descriptors are the reference's) the first time they are asked for.
    fn ref_features(&self, db: &Database, names: &[String]) -> Result<std::rc::Rc<RefFeatures>> {
        if let Some(f) = self.ref_features.borrow().as_ref() {
            if f.names == names {
                return Ok(f.clone());
            }
        }
        let (ids, desc) = load_descriptors(db, names, self.config.features.extractor)?;
        let vocabulary = Vocabulary::load(&self.reference.vocabulary())?;
        let words = vocabulary.words_of_all(&desc);
        let index = Index::build(vocabulary.num_words(), &words);
        let f = std::rc::Rc::new(RefFeatures {
            names: names.to_vec(),
            ids,
            desc,
            vocabulary,
            index,
        });
        *self.ref_features.borrow_mut() = Some(f.clone());
        Ok(f)
    }

    /// `p` relative to the workspace root, for stage names.
    fn rel(&self, p: &Path) -> String {
        p.strip_prefix(self.ws.root())
            .unwrap_or(p)
            .display()
            .to_string()
    }

    /// A fresh scratch folder for `stage` of the artifact folder `dir`.
    fn work(&self, stage: &str, dir: &Path) -> Result<PathBuf> {
        let work = self
            .ws
            .tmp_dir()
            .join(format!("{stage}-{}", self.rel(dir).replace('/', "_")));
        if work.exists() {
            std::fs::remove_dir_all(&work).map_err(io_err(&work))?;
        }
        std::fs::create_dir_all(&work).map_err(io_err(&work))?;
        Ok(work)
    }
}

/// Stage 1.1's record (`queries/<id>/features/features.json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
struct QueryFeatures {
    /// The SIFT first octave the frames were described at (`[sift] query_first_octave`,
    /// decided).
    first_octave: i32,
    extraction: ExtractionSummary,
}

/// Stage 1.2's record (`queries/<id>/matched/matched.json`): which images the query's
/// database holds and which pairs were matched.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Matched {
    /// Image ids of the query frames, in frame order.
    q_ids: Vec<ImageId>,
    /// Image ids and names of the reference frames in the reference model.
    ref_ids: Vec<ImageId>,
    ref_names: Vec<String>,
    /// Query↔reference pairs matched: (query index, reference index).
    qr: Vec<(usize, usize)>,
    pairs_query_query: usize,
    seconds: LocalizeSeconds,
}

/// Stage 2's record (`queries/<id>/refined/refined.json`).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct Refined {
    /// Per query frame given rotated copies: the keypoint index where they start.
    rotated_from: BTreeMap<ImageId, u32>,
    seconds: f64,
}

/// The placement's record (`<run>/placement.json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Placement {
    /// Per placed query frame: its registration round (1-based), or 0 when the mapper placed
    /// it (`extend`).
    round_of: BTreeMap<ImageId, usize>,
    reference_max_center_change: f64,
    seconds: f64,
}

/// `raul localize` for one query, as separate stages that each skip what they have done, so
/// an interrupted localization resumes at the stage it stopped in:
/// 1. Stage 1.1 — query features into a copy of the reference database
///    (`queries/<id>/features/`); Stage 1.2 — pairs, matching,
///    verification (`queries/<id>/matched/`; shared by every variant of the query);
/// 2. Stage 2 — rotated copies of the frames the reference barely sees
///    (`queries/<id>/refined/`; shared by the variants with rotation refinement);
/// 3. placement against the fixed reference by the strategy (`<run>/model/`);
/// 4. the trajectory with each frame's route and quality (`<run>/trajectory.csv`).
pub fn run(
    config: &PhantomConfig,
    ws: &Workspace,
    colmap: &Colmap,
    req: &LocalizeRequest,
    force: bool,
    progress: &Progress,
) -> Result<LocalizeSummary> {
    let r = run_stages(config, ws, colmap, req, force, progress);
    // The outcome of the latest attempt: a failure leaves the earlier results on disk but
    // marks them superseded (`failed.json`), so metrics and studies do not pass them off as
    // current; a success removes the mark.
    let marker = failed_marker(&QueryPaths::new(ws, config, req).dir);
    match &r {
        Ok(_) => {
            let _ = std::fs::remove_file(&marker);
        }
        // Only where earlier results exist to be marked.
        Err(e) if !matches!(e, Error::Locked { .. }) => {
            if marker.parent().is_some_and(|d| d.is_dir()) {
                let _ = write_json_atomic(
                    &marker,
                    &FailedAttempt {
                        error: e.to_string(),
                        failed_unix_s: crate::workspace::now_unix_s(),
                    },
                );
            }
        }
        Err(_) => {}
    }
    r
}

/// `failed.json` in a query's folder: its latest localization failed.
pub fn failed_marker(query_dir: &Path) -> PathBuf {
    query_dir.join("failed.json")
}

/// What `failed.json` holds.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FailedAttempt {
    pub error: String,
    pub failed_unix_s: u64,
}

/// The latest localization of query `id` (the configured variant) failed: its error.
pub fn latest_failure(ws: &Workspace, id: &str) -> Option<FailedAttempt> {
    read_json(&failed_marker(&ws.query_dir(id))).ok()
}

fn run_stages(
    config: &PhantomConfig,
    ws: &Workspace,
    colmap: &Colmap,
    req: &LocalizeRequest,
    force: bool,
    progress: &Progress,
) -> Result<LocalizeSummary> {
    let reference = SfmPaths {
        dir: ws.reference_dir(),
    };
    let (config, ref_set, set) = prepare(
        config,
        ws,
        &req.query_id,
        &[
            reference.database(),
            reference.vocabulary(),
            reference.summary(),
            reference.model().join("images.bin"),
        ],
        progress,
    )?;
    let ctx = Ctx::new(&config, ws, colmap, progress, &req.query_id, ref_set, set);
    let out = QueryPaths::new(ws, &config, req);

    let (features, features_ran) = query_features(&ctx, &out, force)?;
    let (matched, matched_ran) = match_query(&ctx, &out, &features, force || features_ran)?;
    let (refined, refined_ran) = if req.rotation_refinement {
        refine_query(&ctx, &out, &matched, force || matched_ran)?
    } else {
        (Refined::default(), false)
    };
    let db_dir = if req.rotation_refinement {
        out.refined_dir()
    } else {
        out.matched_dir()
    };
    let (placement, placed_ran) = place_query(
        &ctx,
        &out,
        req,
        &matched,
        &db_dir,
        force || matched_ran || refined_ran,
    )?;
    write_trajectory(
        &ctx,
        &out,
        req,
        &matched,
        &refined,
        &placement,
        &db_dir,
        force || placed_ran,
    )
}

/// Stage 1.1 of `query_id` alone: its frames and their SIFT (`queries/<id>/features/`). It
/// needs only the reference's database, not its model, so `raul run` extracts the queries'
/// features while the reference is still being mapped. Returns whether it ran (`false`: up
/// to date).
pub fn extract_features(
    config: &PhantomConfig,
    ws: &Workspace,
    colmap: &Colmap,
    query_id: &str,
    progress: &Progress,
) -> Result<bool> {
    let database = SfmPaths {
        dir: ws.reference_dir(),
    }
    .database();
    let (config, ref_set, set) = prepare(config, ws, query_id, &[database], progress)?;
    let ctx = Ctx::new(&config, ws, colmap, progress, query_id, ref_set, set);
    let req = LocalizeRequest::from_config(&config, query_id);
    let out = QueryPaths::new(ws, &config, &req);
    Ok(query_features(&ctx, &out, false)?.1)
}

/// The query's config (its `[sift]` overrides, the first octave decided), the reference's
/// frames and the query's (extracted if need be, and checked to be filmed like the
/// reference's), once the reference artifacts in `needed` exist.
fn prepare(
    config: &PhantomConfig,
    ws: &Workspace,
    query_id: &str,
    needed: &[PathBuf],
    progress: &Progress,
) -> Result<(PhantomConfig, FrameSet, FrameSet)> {
    config.video_source(query_id)?;
    // This query's [sift] overrides, if any (detection only: compatible with the reference).
    let mut config = config.for_video(query_id).into_owned();
    if let Some(p) = needed.iter().find(|p| !p.is_file()) {
        return Err(Error::input(
            ws.reference_dir(),
            format!(
                "no finished reference reconstruction ({} is missing); run `raul reference {}` first",
                p.display(),
                config.source.display()
            ),
        ));
    }
    let reference_db = SfmPaths {
        dir: ws.reference_dir(),
    }
    .database();
    if let Some(octave) = auto_first_octave(&config, query_id, &reference_db)? {
        config.sift.first_octave = octave;
    }
    let ref_set = FrameSet::load(&ws.frames_dir(REFERENCE_ID))?;
    let (set, _) = frames::run(&config, ws, query_id, false, &mut |d, t| {
        progress.update("frames", d, t)
    })?;
    if set.camera != ref_set.camera {
        return Err(Error::input(
            &set.source,
            format!(
                "query frames are {}x{} with camera {:?}, the reference's {}x{} with {:?}: a query must be filmed and extracted like the reference",
                set.width, set.height, set.camera.params, ref_set.width, ref_set.height, ref_set.camera.params
            ),
        ));
    }
    Ok((config, ref_set, set))
}

/// The first octave `[sift] query_first_octave = "auto"` gives this query (`None` when the
/// query's is fixed): 0 when the reference's frames keep enough keypoints at the scales
/// octave 0 detects, else the reference's own.
fn auto_first_octave(
    config: &PhantomConfig,
    query_id: &str,
    reference_db: &Path,
) -> Result<Option<i32>> {
    let own = config.query_sift(query_id).and_then(|s| s.first_octave);
    if !config.sift.query_first_octave.is_auto() || own.is_some() {
        return Ok(None);
    }
    let per_frame = Database::open(reference_db)?
        .mean_keypoints_at_scale(QueryFirstOctave::OCTAVE0_MIN_SCALE_PX)?;
    let octave = match per_frame {
        Some(n) if n >= QueryFirstOctave::AUTO_MIN_KEYPOINTS => 0.max(config.sift.first_octave),
        _ => config.sift.first_octave,
    };
    tracing::info!(
        query = query_id,
        reference_keypoints_at_octave0_scales = per_frame,
        first_octave = octave,
        "query_first_octave = \"auto\""
    );
    Ok(Some(octave))
}

/// The reference's descriptors must be the configured extractor's: a query's features are
/// matched against them (SIFT's are 128 bytes, XFeat's 64).
fn check_reference_extractor(
    db_path: &Path,
    ref_set: &FrameSet,
    config: &PhantomConfig,
) -> Result<()> {
    let db = Database::open(db_path)?;
    let dim = match ref_set.frames.first().map(|f| ref_set.colmap_name(f)) {
        Some(n) => match db.image_id(&n)? {
            Some(id) => db.read_descriptors(id)?.map(|d| d.dim),
            None => None,
        },
        None => None,
    };
    let (want, name) = match config.features.extractor {
        Extractor::Sift => (128, "sift"),
        Extractor::Xfeat => (crate::features::xfeat::DESCRIPTOR_DIM, "xfeat"),
    };
    match dim {
        Some(d) if d != want => Err(Error::config(
            &config.source,
            "features.extractor",
            format!(
                "the reference was extracted with the other extractor ({d}-column descriptors; \"{name}\" gives {want}): the reference and its queries must use the same one; run `raul reference {}` again",
                config.source.display()
            ),
        )),
        _ => Ok(()),
    }
}

/// Stage 1.1: the query's SIFT into a copy of the reference database, with the reference's
/// camera (`queries/<id>/features/`). Returns its record and whether it ran.
fn query_features(ctx: &Ctx, out: &QueryPaths, force: bool) -> Result<(QueryFeatures, bool)> {
    let (config, ws, colmap, progress) = (ctx.config, ctx.ws, ctx.colmap, ctx.progress);
    let dir = out.features_dir();
    let reference_db = ctx.reference.database();
    let frames_dir = ws.frames_dir(ctx.query_id);
    let stage = ws.stage(
        &format!("{}/extract", ctx.rel(&dir)),
        &[&reference_db, &frames_dir],
        &config.features_key(),
    )?;
    if !force && stage.is_done() {
        if let Ok(f) = read_json::<QueryFeatures>(&dir.join("features.json")) {
            return Ok((f, false));
        }
    }
    stage.invalidate()?;
    let work = ctx.work("features", &dir)?;
    let db_path = work.join("database.db");
    std::fs::copy(&reference_db, &db_path).map_err(io_err(&db_path))?;
    let ref_set = &ctx.ref_set;
    let ref_camera = {
        let db = Database::open(&db_path)?;
        let first = ref_set
            .frames
            .first()
            .map(|f| ref_set.colmap_name(f))
            .unwrap_or_default();
        let id = db.image_id(&first)?.ok_or_else(|| {
            Error::artifact(&db_path, "the reference database has no reference frames")
        })?;
        db.images()?
            .into_iter()
            .find(|i| i.image_id == id)
            .map(|i| i.camera_id)
            .unwrap_or(1)
    };
    check_reference_extractor(&db_path, ref_set, config)?;
    let ex = config.extraction();
    let extraction = extract::extract(
        colmap,
        &db_path,
        &ws.frames_root(),
        &ctx.set,
        ex,
        CameraSource::Existing(ref_camera),
        &mut |d, t| progress.update(ex.label(), d, t),
    )?;
    tracing::info!(
        query = ctx.query_id,
        frames = extraction.images,
        mean_keypoints = extraction.mean_keypoints,
        seconds = extraction.seconds,
        "query features"
    );
    let features = QueryFeatures {
        first_octave: config.sift.first_octave,
        extraction,
    };
    write_json_atomic(&work.join("features.json"), &features)?;
    std::fs::create_dir_all(&out.query_dir).map_err(io_err(&out.query_dir))?;
    replace_dir(&work, &dir)?;
    stage.finish(&[&dir])?;
    Ok((features, true))
}

/// Stage 1.2: pairs query↔query (temporal window + retrieval) and query↔reference
/// (retrieval), Rust matching, verification, into a copy of Stage 1.1's database. Returns its
/// record and whether it ran.
fn match_query(
    ctx: &Ctx,
    out: &QueryPaths,
    features: &QueryFeatures,
    force: bool,
) -> Result<(Matched, bool)> {
    let (config, ws, colmap, progress) = (ctx.config, ctx.ws, ctx.colmap, ctx.progress);
    let dir = out.matched_dir();
    let reference = &ctx.reference;
    let stage = ws.stage(
        &format!("{}/match", ctx.rel(&dir)),
        &[&out.features_dir(), &reference.model()],
        &(&config.retrieval, config.matching_key()),
    )?;
    if !force && stage.is_done() {
        if let Ok(m) = read_json::<Matched>(&dir.join("matched.json")) {
            return Ok((m, false));
        }
    }
    stage.invalidate()?;
    let work = ctx.work("match", &dir)?;
    let db_path = work.join("database.db");
    let features_db = out.features_dir().join("database.db");
    std::fs::copy(&features_db, &db_path).map_err(io_err(&db_path))?;
    let mut seconds = LocalizeSeconds {
        extraction: features.extraction.seconds,
        ..Default::default()
    };
    let ref_model = Reconstruction::read(&reference.model())?;
    let (ref_set, set) = (&ctx.ref_set, &ctx.set);

    let t = Instant::now();
    let mut db = Database::open(&db_path)?;
    // Only reference frames in the reference model can give a query frame 3-D points.
    let ref_names: Vec<String> = ref_set
        .frames
        .iter()
        .map(|f| ref_set.colmap_name(f))
        .filter(|n| ref_model.image_by_name(n).is_some())
        .collect();
    let q_names: Vec<String> = set.frames.iter().map(|f| set.colmap_name(f)).collect();
    let rf = ctx.ref_features(&db, &ref_names)?;
    let (ref_ids, ref_desc, ref_index) = (rf.ids.clone(), &rf.desc, &rf.index);
    let (q_ids, q_desc) = load_descriptors(&db, &q_names, config.features.extractor)?;
    let vocabulary = &rf.vocabulary;
    let q_words: Vec<Vec<u32>> = vocabulary.words_of_all(&q_desc);
    let q_index = Index::build(vocabulary.num_words(), &q_words);
    let r = &config.retrieval;
    let (qq, _) = frame_pairs(
        &q_words,
        &q_index,
        r.query_temporal_window as usize,
        r.query_top_k_same_video as usize,
    );
    let mut qr = Vec::new();
    for (i, w) in q_words.iter().enumerate() {
        for (j, _) in ref_index.top_k(w, r.top_k as usize, |_| false) {
            qr.push((i, j));
        }
    }
    seconds.retrieval = t.elapsed().as_secs_f64();

    let t = Instant::now();
    // One list of images: query frames, then reference frames.
    let nq = q_desc.len();
    let all_desc: Vec<&DescriptorMatrix> = q_desc.iter().chain(ref_desc.iter()).collect();
    let all_ids: Vec<ImageId> = q_ids.iter().chain(&ref_ids).copied().collect();
    let all_names: Vec<&String> = q_names.iter().chain(&ref_names).collect();
    let pairs: Vec<(usize, usize)> = qq
        .iter()
        .copied()
        .chain(qr.iter().map(|&(i, j)| (i, nq + j)))
        .collect();
    let opts = config.match_options();
    let total = pairs.len() as u64;
    let matches = match_pairs(&all_desc, &pairs, &opts, &|d| {
        progress.update("matching", d, total)
    });
    let min = config.matching.min_num_matches as usize;
    let mut pair_lines = String::new();
    db.transaction(|db| {
        for (&(i, j), m) in pairs.iter().zip(&matches) {
            if m.len() < min {
                continue;
            }
            db.write_matches(all_ids[i], all_ids[j], m)?;
            db.record_provenance(all_ids[i], all_ids[j], "initial", 0, m.len())?;
            pair_lines += &format!("{} {}\n", all_names[i], all_names[j]);
        }
        Ok(())
    })?;
    drop(db);
    let pairs_file = work.join("pairs.txt");
    write_atomic(&pairs_file, pair_lines.as_bytes())?;
    seconds.matching = t.elapsed().as_secs_f64();
    let t = Instant::now();
    verify(colmap, &db_path, &pairs_file, config, progress)?;
    seconds.verification = t.elapsed().as_secs_f64();

    let matched = Matched {
        q_ids,
        ref_ids,
        ref_names,
        qr,
        pairs_query_query: qq.len(),
        seconds,
    };
    write_json_atomic(&work.join("matched.json"), &matched)?;
    std::fs::create_dir_all(&out.query_dir).map_err(io_err(&out.query_dir))?;
    replace_dir(&work, &dir)?;
    stage.finish(&[&dir])?;
    Ok((matched, true))
}

/// Stage 2: rotated copies of the query frames with too few verified matches to the
/// reference, into a copy of Stage 1.2's database. Returns its record and whether it ran.
fn refine_query(
    ctx: &Ctx,
    out: &QueryPaths,
    matched: &Matched,
    force: bool,
) -> Result<(Refined, bool)> {
    let (config, ws) = (ctx.config, ctx.ws);
    let dir = out.refined_dir();
    let l = &config.localization;
    let stage = ws.stage(
        &format!("{}/refine", ctx.rel(&dir)),
        &[&out.matched_dir()],
        &(
            l.rotation_min_reference_matches,
            &l.rotation_angles_deg,
            config.features_key(),
            &config.retrieval,
            config.matching_key(),
        ),
    )?;
    if !force && stage.is_done() {
        if let Ok(r) = read_json::<Refined>(&dir.join("refined.json")) {
            return Ok((r, false));
        }
    }
    stage.invalidate()?;
    let t = Instant::now();
    let work = ctx.work("refine", &dir)?;
    let db_path = work.join("database.db");
    let src = out.matched_dir().join("database.db");
    std::fs::copy(&src, &db_path).map_err(io_err(&db_path))?;
    let mut db = Database::open(&db_path)?;
    let support = reference_support(
        &db,
        &matched.q_ids,
        &matched
            .qr
            .iter()
            .map(|&(i, j)| (i, matched.ref_ids[j]))
            .collect::<Vec<_>>(),
    )?;
    let weak: Vec<usize> = (0..matched.q_ids.len())
        .filter(|&i| support[i] < l.rotation_min_reference_matches as usize)
        .collect();
    let mut rotated_from: HashMap<ImageId, u32> = HashMap::new();
    if !weak.is_empty() {
        tracing::info!(query = %ctx.query_id, frames = weak.len(), "rotation refinement");
        let rf = ctx.ref_features(&db, &matched.ref_names)?;
        refine_rotated(
            ctx,
            &work,
            &mut db,
            &weak,
            &matched.q_ids,
            &matched.ref_ids,
            &rf.desc,
            &rf.vocabulary,
            &rf.index,
            &mut rotated_from,
        )?;
    }
    drop(db);
    let refined = Refined {
        rotated_from: rotated_from.into_iter().collect(),
        seconds: t.elapsed().as_secs_f64(),
    };
    write_json_atomic(&work.join("refined.json"), &refined)?;
    // Only the database and the record are the artifact (the rotated frames were scratch).
    for e in std::fs::read_dir(&work).map_err(io_err(&work))? {
        let p = e.map_err(io_err(&work))?.path();
        if p.is_dir() {
            std::fs::remove_dir_all(&p).map_err(io_err(&p))?;
        }
    }
    replace_dir(&work, &dir)?;
    stage.finish(&[&dir])?;
    Ok((refined, true))
}

/// Placement against the fixed reference by the request's strategy, from the database in
/// `db_dir`. Returns its record and whether it ran.
fn place_query(
    ctx: &Ctx,
    out: &QueryPaths,
    req: &LocalizeRequest,
    matched: &Matched,
    db_dir: &Path,
    force: bool,
) -> Result<(Placement, bool)> {
    let (config, ws) = (ctx.config, ctx.ws);
    let reference = &ctx.reference;
    let l = &config.localization;
    let stage = ws.stage(
        &format!("{}/place", ctx.rel(&out.dir)),
        &[db_dir, &reference.model()],
        &(
            req.strategy,
            l.max_rounds,
            l.triangulator,
            config.localization_min_inliers(),
            config.matching.min_num_inliers,
            MAPPER_SCHEDULE,
        ),
    )?;
    if !force && stage.is_done() {
        if let Ok(p) = read_json::<Placement>(&out.dir.join("placement.json")) {
            if out.model().join("images.bin").is_file() {
                return Ok((p, false));
            }
        }
    }
    stage.invalidate()?;
    let t = Instant::now();
    let work = ctx.work("place", &out.dir)?;
    // COLMAP's registrator and mapper write into the database they are given: they get a
    // copy, so the input (this stage's fingerprint) is not changed and a rerun is up to date.
    let db_path = work.join("database.db");
    let db_src = db_dir.join("database.db");
    std::fs::copy(&db_src, &db_path).map_err(io_err(&db_src))?;
    let ref_model = Reconstruction::read(&reference.model())?;
    let query_id_set: std::collections::HashSet<ImageId> = matched.q_ids.iter().copied().collect();
    let (model, round_of) = match req.strategy {
        LocalizationStrategy::Register => {
            let (model, _, round_of) =
                register_rounds(ctx, &work, &db_path, &reference.model(), &query_id_set)?;
            (model, round_of)
        }
        LocalizationStrategy::Extend => {
            let (registered, dir, mut round_of) =
                register_rounds(ctx, &work, &db_path, &reference.model(), &query_id_set)?;
            if round_of.len() == query_id_set.len() {
                (registered, round_of)
            } else {
                let model = mapper_fixed(
                    ctx,
                    &work,
                    &db_path,
                    &dir,
                    &ref_model,
                    query_id_set.len() - round_of.len(),
                )?;
                // Round 0: placed by the mapper. A registered frame the mapper dropped is gone.
                round_of.retain(|id, _| model.images.contains_key(id));
                for id in model.images.keys() {
                    if query_id_set.contains(id) {
                        round_of.entry(*id).or_insert(0);
                    }
                }
                (model, round_of)
            }
        }
        LocalizationStrategy::Mapper => {
            let model = mapper_fixed(
                ctx,
                &work,
                &db_path,
                &reference.model(),
                &ref_model,
                query_id_set.len(),
            )?;
            let round_of = model
                .images
                .keys()
                .filter(|id| query_id_set.contains(id))
                .map(|id| (*id, 1))
                .collect();
            (model, round_of)
        }
    };
    let reference_max_center_change =
        check_reference_unchanged(&reference.model(), &ref_model, &model, req.strategy)?;
    let model_tmp = work.join("model_out");
    model.write_bin(&model_tmp)?;
    let placement = Placement {
        round_of: round_of.into_iter().collect(),
        reference_max_center_change,
        seconds: t.elapsed().as_secs_f64(),
    };
    std::fs::create_dir_all(&out.dir).map_err(io_err(&out.dir))?;
    replace_dir(&model_tmp, &out.model())?;
    write_json_atomic(&out.dir.join("placement.json"), &placement)?;
    let _ = std::fs::remove_dir_all(&work);
    stage.finish(&[&out.model(), &out.dir.join("placement.json")])?;
    Ok((placement, true))
}

/// The trajectory of the placed model: per frame its route and quality, untrusted poses
/// left out; `trajectory.csv`, `.tum` and `localization.json` of the run.
#[allow(clippy::too_many_arguments)]
fn write_trajectory(
    ctx: &Ctx,
    out: &QueryPaths,
    req: &LocalizeRequest,
    matched: &Matched,
    refined: &Refined,
    placement: &Placement,
    db_dir: &Path,
    force: bool,
) -> Result<LocalizeSummary> {
    let (config, ws) = (ctx.config, ctx.ws);
    let stage = ws.stage(
        &format!("{}/localize", ctx.rel(&out.dir)),
        &[&out.model(), &out.dir.join("placement.json")],
        &(
            req,
            config.localization_min_inliers(),
            config.localization.max_reprojection_error_px,
        ),
    )?;
    if !force && stage.is_done() {
        if let Ok(s) = read_json::<LocalizeSummary>(&out.summary()) {
            return Ok(LocalizeSummary {
                up_to_date: true,
                ..s
            });
        }
    }
    stage.invalidate()?;
    let model = Reconstruction::read(&out.model())?;
    let set = &ctx.set;
    let nq = matched.q_ids.len();
    let min_inliers = config.localization_min_inliers() as usize;
    let max_error = config.localization.max_reprojection_error_px;
    let mut untrusted = 0;
    let mut results = Vec::with_capacity(nq);
    for (i, f) in set.frames.iter().enumerate() {
        let id = matched.q_ids[i];
        let placed = model.images.get(&id).and_then(|im| {
            let (inliers, error) = frame_fit(&model, im)?;
            if inliers < min_inliers || error > max_error {
                untrusted += 1;
                return None;
            }
            let rotated = refined
                .rotated_from
                .get(&id)
                .map(|&start| {
                    im.points2d
                        .iter()
                        .skip(start as usize)
                        .any(|p| p.point3d_id.is_some())
                })
                .unwrap_or(false);
            let how = match placement.round_of.get(&id).copied().unwrap_or(1) {
                0 => How::Mapped,
                _ if rotated => How::RotationRefined,
                1 => How::Initial,
                _ => How::Indirect,
            };
            Some((how, inliers, error, im.world_to_camera()))
        });
        results.push(TrajectoryFrame {
            frame: f.name.clone(),
            t_s: f.t_s,
            localization: placed.map(|(how, inliers, error, world_to_camera)| Localized {
                stage: how.into(),
                inliers,
                quality: Quality {
                    reprojection_error_px: Some(error),
                    anchor_gap_s: None,
                },
                world_to_camera,
                camera_to_ct: None,
            }),
        });
    }
    set_anchor_gaps(&mut results);
    let count = |h: How| {
        results
            .iter()
            .filter(|r| r.localization.is_some_and(|l| l.stage == h.into()))
            .count()
    };
    let localized = results.iter().filter(|r| r.localized()).count();
    let mut per_round: BTreeMap<usize, usize> = BTreeMap::new();
    for r in placement.round_of.values() {
        *per_round.entry(*r).or_default() += 1;
    }
    // Rounds in order, the mapper's frames (round 0) last.
    let mapped_last = per_round.remove(&0);
    let mut acc = 0;
    let registered_per_round: Vec<usize> = per_round
        .values()
        .chain(mapped_last.as_ref())
        .map(|n| {
            acc += n;
            acc
        })
        .collect();
    let mut seconds = matched.seconds.clone();
    seconds.rotation_refinement = refined.seconds;
    seconds.localization = placement.seconds;
    let total_s = seconds.extraction
        + seconds.retrieval
        + seconds.matching
        + seconds.verification
        + seconds.rotation_refinement
        + seconds.localization;
    let verified_pairs = Database::open(&db_dir.join("database.db"))?
        .two_view_geometries()?
        .len();
    let summary = LocalizeSummary {
        query_id: req.query_id.clone(),
        variant: req.variant(config),
        strategy: req.strategy,
        rotation_refinement: req.rotation_refinement,
        frames: nq,
        localized,
        coverage_pct: 100.0 * localized as f64 / nq.max(1) as f64,
        initial: count(How::Initial),
        rotation_refined: count(How::RotationRefined),
        indirect: count(How::Indirect),
        mapped: count(How::Mapped),
        untrusted,
        min_num_inliers: min_inliers as u32,
        registered_per_round,
        frames_with_rotated_copies: refined.rotated_from.len(),
        sift_first_octave: Some(config.sift.first_octave),
        pairs_query_query: matched.pairs_query_query,
        pairs_query_reference: matched.qr.len(),
        verified_pairs,
        reference_max_center_change: placement.reference_max_center_change,
        seconds_per_frame: total_s / nq.max(1) as f64,
        seconds,
        up_to_date: false,
        computed_unix_s: crate::workspace::now_unix_s(),
    };
    // Model-frame poses, and CT poses when the reference is registered (`raul register`
    // rewrites them in existing trajectories).
    let trajectory = Trajectory::new(results)
        .with_model_to_ct(crate::pipeline::register::load_model_to_ct(ws)?.as_ref());
    std::fs::create_dir_all(&out.dir).map_err(io_err(&out.dir))?;
    trajectory.write_csv(&out.trajectory_csv())?;
    trajectory.write_tum(&out.trajectory_tum())?;
    write_json_atomic(&out.summary(), &summary)?;
    stage.finish(&[&out.trajectory_csv(), &out.trajectory_tum(), &out.summary()])?;
    Ok(summary)
}

/// A placed frame's inliers (2-D points with a 3-D point) and their mean reprojection error in
/// pixels; `None` when its camera is missing from the model.
fn frame_fit(model: &Reconstruction, im: &crate::colmap::model::Image) -> Option<(usize, f64)> {
    let camera = model.cameras.get(&im.camera_id)?;
    let w2c = im.world_to_camera().0;
    let (mut n, mut sum) = (0usize, 0.0f64);
    for p in &im.points2d {
        let Some(x) = p.point3d_id.and_then(|id| model.points3d.get(&id)) else {
            continue;
        };
        let pc = w2c * nalgebra::Point3::from(x.xyz);
        let err = match camera.project(&pc.coords) {
            Some(uv) => ((uv.x - p.xy[0]).powi(2) + (uv.y - p.xy[1]).powi(2)).sqrt(),
            // Behind the camera: as bad as it gets.
            None => f64::INFINITY,
        };
        n += 1;
        sum += err;
    }
    Some((
        n,
        if n == 0 {
            f64::INFINITY
        } else {
            sum / n as f64
        },
    ))
}

/// Each localized frame's time to the nearest frame placed directly against the reference
/// (`None` when the video has none).
fn set_anchor_gaps(frames: &mut [TrajectoryFrame]) {
    let anchors: Vec<f64> = frames
        .iter()
        .filter(|f| {
            f.localization
                .is_some_and(|l| l.stage.is_reference_anchored())
        })
        .map(|f| f.t_s)
        .collect();
    for f in frames.iter_mut() {
        let t = f.t_s;
        if let Some(l) = f.localization.as_mut() {
            // `anchors` is in time order: the nearest is next to the insertion point.
            let k = anchors.partition_point(|&a| a < t);
            l.quality.anchor_gap_s = [k.checked_sub(1), Some(k)]
                .into_iter()
                .flatten()
                .filter_map(|j| anchors.get(j))
                .map(|a| (a - t).abs())
                .min_by(f64::total_cmp);
        }
    }
}

/// Per query frame: the most verified inliers it has with any reference frame.
fn reference_support(
    db: &Database,
    q_ids: &[ImageId],
    qr: &[(usize, ImageId)],
) -> Result<Vec<usize>> {
    let mut best = vec![0usize; q_ids.len()];
    for &(i, rid) in qr {
        if let Some(g) = db.two_view_geometry(q_ids[i], rid)? {
            best[i] = best[i].max(g.inliers.len());
        }
    }
    Ok(best)
}

/// Stage 2: rotated copies of the `weak` query frames, described by COLMAP, keypoints mapped
/// back and appended to the frame, matched to retrieved reference frames, verified.
#[allow(clippy::too_many_arguments)]
fn refine_rotated(
    ctx: &Ctx,
    work: &Path,
    db: &mut Database,
    weak: &[usize],
    q_ids: &[ImageId],
    ref_ids: &[ImageId],
    ref_desc: &[DescriptorMatrix],
    vocabulary: &Vocabulary,
    ref_index: &Index,
    rotated_from: &mut HashMap<ImageId, u32>,
) -> Result<()> {
    let set = &ctx.set;
    let mut pair_lines = String::new();
    let angles: Vec<Rotation> = ctx
        .config
        .localization
        .rotation_angles_deg
        .iter()
        .filter_map(|&d| Rotation::from_degrees(d))
        .collect();
    let ref_names: HashMap<ImageId, String> = db
        .images()?
        .into_iter()
        .map(|i| (i.image_id, i.name))
        .collect();
    let names: Vec<String> = weak
        .iter()
        .map(|&i| set.colmap_name(&set.frames[i]))
        .collect();
    for rot in angles {
        let root = work.join(format!("rotated_{}", rot.degrees()));
        let scratch = rotated_features(ctx, &root, weak, &names, rot)?;
        let scratch_db = Database::open(&scratch)?;
        let copies = append_copies(
            db,
            &scratch_db,
            (weak, &names, q_ids),
            (set.width, set.height),
            rot,
            rotated_from,
            ctx.config.features.extractor,
        )?;
        pair_lines += &match_copies(
            ctx,
            db,
            &copies,
            (weak, q_ids),
            (ref_ids, ref_desc, &ref_names),
            (vocabulary, ref_index),
            rot,
        )?;
        drop(scratch_db);
        let _ = std::fs::remove_dir_all(&root);
    }
    let pairs_file = work.join("pairs_rotated.txt");
    write_atomic(&pairs_file, pair_lines.as_bytes())?;
    verify(ctx.colmap, db.path(), &pairs_file, ctx.config, ctx.progress)?;
    Ok(())
}

/// The `weak` frames (COLMAP names `names`) rotated by `rot` under `root`, with the FOV mask
/// rotated alike, and their SIFT features in a scratch database (its path).
fn rotated_features(
    ctx: &Ctx,
    root: &Path,
    weak: &[usize],
    names: &[String],
    rot: Rotation,
) -> Result<PathBuf> {
    let (config, ws, set) = (ctx.config, ctx.ws, &ctx.set);
    let img_dir = root.join(&set.video_id);
    std::fs::create_dir_all(&img_dir).map_err(io_err(&img_dir))?;
    weak.par_iter().try_for_each(|&i| -> Result<()> {
        let src = ws.frames_dir(&set.video_id).join(&set.frames[i].name);
        let img = image::open(&src)
            .map_err(|e| Error::input(&src, format!("unreadable frame: {e}")))?
            .to_rgb8();
        let dst = img_dir.join(&set.frames[i].name);
        crate::features::rotate::save_png_fast(&rot.apply(&img), &dst).map_err(Error::write(&dst))
    })?;
    let mask = match set.has_mask() {
        true => {
            let m = image::open(ws.fov_mask(&set.video_id))
                .map_err(|e| {
                    Error::input(ws.fov_mask(&set.video_id), format!("unreadable mask: {e}"))
                })?
                .to_luma8();
            let p = root.join("fov_mask.png");
            rot.apply_gray(&m).save(&p).map_err(Error::write(&p))?;
            Some(p)
        }
        false => None,
    };
    let scratch = root.join("rotated.db");
    ctx.colmap.create_database(&scratch)?;
    let ex = config.extraction();
    extract::extract_images(
        ctx.colmap,
        &scratch,
        root,
        names,
        mask.as_deref(),
        ex,
        CameraSource::Any,
        &mut |d, t| {
            ctx.progress
                .update(&format!("{} {}°", ex.label(), rot.degrees()), d, t)
        },
    )?;
    Ok(scratch)
}

/// The rotated copies' descriptors and, for each, where its keypoints start among its
/// frame's.
struct Copies {
    descriptors: Vec<DescriptorMatrix>,
    offsets: Vec<u32>,
}

/// Append each rotated copy's keypoints (mapped back to the frame of `w × h`) and
/// descriptors to its original frame in `db`; the first copy's start is kept in
/// `rotated_from`.
fn append_copies(
    db: &mut Database,
    scratch_db: &Database,
    (weak, names, q_ids): (&[usize], &[String], &[ImageId]),
    (w, h): (u32, u32),
    rot: Rotation,
    rotated_from: &mut HashMap<ImageId, u32>,
    extractor: Extractor,
) -> Result<Copies> {
    let mut descriptors = Vec::with_capacity(weak.len());
    let mut offsets = Vec::with_capacity(weak.len());
    db.transaction(|db| {
        for (k, &i) in weak.iter().enumerate() {
            let sid = scratch_db
                .image_id(&names[k])?
                .ok_or_else(|| Error::artifact(scratch_db.path(), "rotated frame missing"))?;
            let kp_rot = scratch_db
                .read_keypoints(sid)?
                .unwrap_or_else(|| Keypoints::new(6, Vec::new()).unwrap());
            let d_rot = scratch_db.read_descriptors(sid)?.unwrap_or(Descriptors {
                dim: 128,
                data: Vec::new(),
            });
            let qid = q_ids[i];
            let mut kp = db
                .read_keypoints(qid)?
                .unwrap_or_else(|| Keypoints::new(6, Vec::new()).unwrap());
            let mut desc = db.read_descriptors(qid)?.unwrap_or(Descriptors {
                dim: 128,
                data: Vec::new(),
            });
            let mapped = rot.keypoints_to_original(&kp_rot, w, h);
            let start = kp.append(&mapped).ok_or_else(|| {
                Error::Internal(
                    "keypoint column counts differ between frame and rotated copy".into(),
                )
            })?;
            desc.data.extend_from_slice(&d_rot.data);
            db.write_keypoints(qid, &kp)?;
            db.write_descriptors(qid, &desc)?;
            rotated_from.entry(qid).or_insert(start as u32);
            offsets.push(start as u32);
            descriptors.push(DescriptorMatrix::from_stored(&d_rot, extractor));
        }
        Ok(())
    })?;
    Ok(Copies {
        descriptors,
        offsets,
    })
}

/// Match each rotated copy against the reference frames it retrieves and merge the matches
/// into its frame's (recorded as `rotation_refined`); the pairs to verify, one line each.
fn match_copies(
    ctx: &Ctx,
    db: &mut Database,
    copies: &Copies,
    (weak, q_ids): (&[usize], &[ImageId]),
    (ref_ids, ref_desc, ref_names): (&[ImageId], &[DescriptorMatrix], &HashMap<ImageId, String>),
    (vocabulary, ref_index): (&Vocabulary, &Index),
    rot: Rotation,
) -> Result<String> {
    let (config, set) = (ctx.config, &ctx.set);
    let opts = config.match_options();
    let min = config.matching.min_num_matches as usize;
    let rotated_words = vocabulary.words_of_all(&copies.descriptors);
    let jobs: Vec<(usize, usize)> = weak
        .iter()
        .enumerate()
        .flat_map(|(k, _)| {
            ref_index
                .top_k(&rotated_words[k], config.retrieval.top_k as usize, |_| {
                    false
                })
                .into_iter()
                .map(move |(j, _)| (k, j))
        })
        .collect();
    let total = jobs.len() as u64;
    let done = std::sync::atomic::AtomicU64::new(0);
    let found: Vec<Vec<(u32, u32)>> = jobs
        .par_iter()
        .map(|&(k, j)| {
            let m = match_descriptors(&copies.descriptors[k], &ref_desc[j], &opts);
            ctx.progress.update(
                "rotated matching",
                done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1,
                total,
            );
            m
        })
        .collect();
    let mut pair_lines = String::new();
    db.transaction(|db| {
        for (&(k, j), m) in jobs.iter().zip(&found) {
            if m.len() < min {
                continue;
            }
            let (qid, rid) = (q_ids[weak[k]], ref_ids[j]);
            let own = db.read_matches(qid, rid)?.unwrap_or_default();
            let Some((merged, added)) = merge_copy_matches(own, m, copies.offsets[k], min) else {
                continue;
            };
            db.write_matches(qid, rid, &merged)?;
            db.delete_two_view_geometry(qid, rid)?;
            db.record_provenance(qid, rid, "rotation_refined", rot.degrees(), added)?;
            let ref_name = ref_names
                .get(&rid)
                .ok_or_else(|| Error::artifact(db.path(), format!("image {rid} missing")))?;
            pair_lines += &format!("{} {}\n", set.colmap_name(&set.frames[weak[k]]), ref_name);
        }
        Ok(())
    })?;
    Ok(pair_lines)
}

/// A frame's own matches to a reference frame with its rotated copy's (copy keypoint `a` is
/// the frame's keypoint `a + offset`), one match per keypoint, as the matcher keeps it: the
/// copy sees the frame's corners again, so a reference keypoint the frame already matches is
/// not matched a second time to the copy's twin of that corner (COLMAP would count one
/// correspondence twice, or drop it as a duplicate with a warning). `None` when the copy adds
/// fewer than `min`; else the merged list and how many the copy added.
fn merge_copy_matches(
    mut own: Vec<(u32, u32)>,
    copy: &[(u32, u32)],
    offset: u32,
    min: usize,
) -> Option<(Vec<(u32, u32)>, usize)> {
    let taken: std::collections::HashSet<u32> = own.iter().map(|m| m.1).collect();
    let added: Vec<(u32, u32)> = copy
        .iter()
        .filter(|&&(_, b)| !taken.contains(&b))
        .map(|&(a, b)| (a + offset, b))
        .collect();
    if added.len() < min {
        return None;
    }
    let n = added.len();
    own.extend(added);
    Some((own, n))
}

fn localization_mapper_args(cmd: ColmapCommand, config: &PhantomConfig) -> ColmapCommand {
    mapper_intrinsics_args(cmd, true)
        .opt(
            "Mapper.abs_pose_min_num_inliers",
            config.localization_min_inliers().to_string(),
        )
        .opt(
            "Mapper.min_num_matches",
            config.matching.min_num_inliers.to_string(),
        )
        // Bundle adjustment on one thread: ceres sums over its threads in the order they
        // finish, so with more the same inputs give trajectories that differ in rounding.
        .opt("Mapper.num_threads", "1")
}

/// An empty folder for the `image_path` of the query's `point_triangulator` and `mapper`:
/// COLMAP reads the images only to colour the points (which nothing of a query uses), and
/// point_triangulator does it whatever `Mapper.extract_colors` says. Reading every frame of
/// the reference and the query back was half of each call (bench phantom 2's 600-frame query:
/// 10.6 s -> 5.6 s, the same poses and points); the points of a query's model are black.
fn no_images(work: &Path) -> Result<PathBuf> {
    let dir = work.join("no_images");
    std::fs::create_dir_all(&dir).map_err(io_err(&dir))?;
    Ok(dir)
}

/// The correspondences RAUL's triangulation between the rounds works from, when the config
/// asks for it (`[localization] triangulator = "raul"`) and RAUL can unproject through every
/// camera of the placement database; `None`: COLMAP's `point_triangulator` (with a warning in
/// the second case).
fn raul_triangulation(
    config: &PhantomConfig,
    db_path: &Path,
    queries: &std::collections::HashSet<ImageId>,
) -> Result<Option<Correspondences>> {
    if config.localization.triangulator != Triangulator::Raul {
        return Ok(None);
    }
    let db = Database::open(db_path)?;
    let mut cameras: Vec<_> = db.images()?.iter().map(|i| i.camera_id).collect();
    cameras.sort_unstable();
    cameras.dedup();
    for id in cameras {
        if let Some((camera, _)) = db.camera(id)? {
            if !supports(&camera) {
                tracing::warn!(
                    model = camera.model.name(),
                    "RAUL cannot unproject through this camera model: COLMAP's \
                     point_triangulator between the registration rounds"
                );
                return Ok(None);
            }
        }
    }
    Ok(Some(Correspondences::new(
        &db.two_view_geometries()?,
        config.matching.min_num_inliers as usize,
        |id| queries.contains(&id),
    )))
}

/// `register`: rounds of `image_registrator` until a round adds no frame, the points of each
/// round's new frames triangulated in between ([`raul_triangulation`] or COLMAP's
/// `point_triangulator`). Returns the final model, its folder and, per registered query
/// frame, its round (1-based).
fn register_rounds(
    ctx: &Ctx,
    work: &Path,
    db_path: &Path,
    reference_model: &Path,
    queries: &std::collections::HashSet<ImageId>,
) -> Result<(Reconstruction, PathBuf, HashMap<ImageId, usize>)> {
    let (config, colmap, progress) = (ctx.config, ctx.colmap, ctx.progress);
    let mut current = reference_model.to_path_buf();
    let mut round_of: HashMap<ImageId, usize> = HashMap::new();
    let mut model = Reconstruction::read(reference_model)?;
    let total = queries.len() as u64;
    let correspondences = raul_triangulation(config, db_path, queries)?;
    for round in 1..=config.localization.max_rounds as usize {
        let registered = work.join(format!("round{round}_registered"));
        let triangulated = work.join(format!("round{round}"));
        for d in [&registered, &triangulated] {
            std::fs::create_dir_all(d).map_err(io_err(d))?;
        }
        let before = round_of.len() as u64;
        colmap.run(
            &localization_mapper_args(
                ColmapCommand::new("image_registrator")
                    .path("database_path", db_path)
                    .path("input_path", &current)
                    .path("output_path", &registered),
                config,
            ),
            &mut |p| {
                if let ColmapProgress::RegisteringImage { .. } = p {
                    progress.update(&format!("registration round {round}"), before, total)
                }
            },
        )?;
        // Which query frames this round registered (image_registrator only adds poses).
        let mut next = Reconstruction::read(&registered)?;
        let mut added = Vec::new();
        for id in next.images.keys() {
            if queries.contains(id) && !round_of.contains_key(id) {
                round_of.insert(*id, round);
                added.push(*id);
            }
        }
        progress.update(
            &format!("registration round {round}"),
            round_of.len() as u64,
            total,
        );
        tracing::info!(
            round,
            added = added.len(),
            registered = round_of.len(),
            "registration round"
        );
        if added.is_empty() || round == config.localization.max_rounds as usize {
            // No next round to triangulate for (the poses are final).
            model = next;
            current = registered;
            break;
        }
        // Points from the new frames, so that frames seeing only other query frames can
        // register in the next round (poses fixed).
        if let Some(corr) = &correspondences {
            let t = Instant::now();
            let stats =
                triangulate_images(&mut next, &added, corr, &TriangulationOptions::default());
            next.write_bin(&triangulated)?;
            tracing::info!(
                round,
                continued = stats.continued,
                created = stats.created,
                observations = stats.created_observations,
                seconds = t.elapsed().as_secs_f64(),
                "triangulated the round's frames"
            );
            model = next;
            current = triangulated;
            continue;
        }
        // COLMAP's point_triangulator re-triangulates every registered frame: the round's
        // largest cost (~5 s a call on the demo), so it is skipped when nothing was added.
        colmap.run(
            &ColmapCommand::new("point_triangulator")
                .path("database_path", db_path)
                .path("image_path", &no_images(work)?)
                .path("input_path", &registered)
                .path("output_path", &triangulated)
                .opt("clear_points", "0")
                // One round of its points-only BA instead of 5: measured on the demo's p03
                // query, 24.6 s → 10.1 s per call, and the next round registered 40 frames
                // instead of 39. And one solver iteration in it: the poses are fixed, so each
                // point is its own small problem that one Gauss-Newton step all but solves;
                // on a bench query (777 frames in the model) 11.2 s → 7.1 s per call.
                .opt("Mapper.ba_global_max_refinements", "1")
                .opt("Mapper.ba_global_max_num_iterations", "1")
                .opt("Mapper.num_threads", "1")
                .opt("Mapper.ba_refine_focal_length", "0")
                .opt("Mapper.ba_refine_principal_point", "0")
                .opt("Mapper.ba_refine_extra_params", "0"),
            &mut |_| {},
        )?;
        model = Reconstruction::read(&triangulated)?;
        current = triangulated;
    }
    Ok((model, current, round_of))
}

/// The mapper continuing from `input_model` (the reference, or the reference with registered
/// query frames) with its images fixed, then the model moved back onto the reference camera
/// centres (COLMAP 3.8 normalises the whole model at every global bundle adjustment).
/// `to_place`: the query frames not yet in `input_model` (for progress).
fn mapper_fixed(
    ctx: &Ctx,
    work: &Path,
    db_path: &Path,
    input_model: &Path,
    ref_model: &Reconstruction,
    to_place: usize,
) -> Result<Reconstruction> {
    let (config, colmap, progress) = (ctx.config, ctx.colmap, ctx.progress);
    let out = work.join("mapper");
    std::fs::create_dir_all(&out).map_err(io_err(&out))?;
    let total = to_place as u64;
    let before = Reconstruction::read(input_model)?.images.len() as u64;
    colmap.run(
        &localization_mapper_args(
            ColmapCommand::new("mapper")
                .path("database_path", db_path)
                .path("image_path", &no_images(work)?)
                .path("input_path", input_model)
                .opt("Mapper.extract_colors", "0")
                .path("output_path", &out)
                .opt("Mapper.fix_existing_images", "1")
                .opt("Mapper.multiple_models", "0")
                // MAPPER_SCHEDULE: no global bundle adjustment while it grows, one short one
                // at the end: the fixed frames hold the gauge and local adjustment places each
                // new frame. On bench phantom 1's p01 (seed 1; 1002 frames fixed) COLMAP's
                // schedule took 350 s and added 23 frames (mapped RMSE 1.30 mm), this one 62 s
                // and added 51 (1.91-2.06 mm; 2 refinements of 50 iterations at the end: 551 s,
                // the same frames, 1.91 mm).
                .opt("Mapper.ba_global_images_ratio", "1000")
                .opt("Mapper.ba_global_points_ratio", "1000")
                .opt("Mapper.ba_global_max_refinements", "1")
                .opt("Mapper.ba_global_max_num_iterations", "10"),
            config,
        ),
        &mut |p| {
            if let ColmapProgress::RegisteringImage { num_registered, .. } = p {
                progress.update(
                    "mapper",
                    num_registered.saturating_sub(before).min(total),
                    total,
                )
            }
        },
    )?;
    let mapped = if out.join("images.bin").is_file() {
        out.clone()
    } else {
        out.join("0")
    };
    if !mapped.join("images.bin").is_file() {
        return Err(Error::artifact(
            &out,
            "colmap mapper returned 0 but wrote no model",
        ));
    }
    let mut centres = String::new();
    for im in ref_model.images.values() {
        let c = im.center();
        centres += &format!("{} {} {} {}\n", im.name, c.x, c.y, c.z);
    }
    let centres_file = work.join("reference_centres.txt");
    write_atomic(&centres_file, centres.as_bytes())?;
    let aligned = work.join("mapper_aligned");
    std::fs::create_dir_all(&aligned).map_err(io_err(&aligned))?;
    let extent = centre_extent(ref_model);
    colmap.run_quiet(
        &ColmapCommand::new("model_aligner")
            .path("input_path", &mapped)
            .path("output_path", &aligned)
            .path("ref_images_path", &centres_file)
            .opt("ref_is_gps", "0")
            .opt("alignment_type", "custom")
            .opt("robust_alignment", "1")
            .opt(
                "robust_alignment_max_error",
                format!("{}", (1e-3 * extent).max(1e-9)),
            ),
    )?;
    Reconstruction::read(&aligned)
}

fn centre_extent(model: &Reconstruction) -> f64 {
    let mut lo = nalgebra::Vector3::repeat(f64::MAX);
    let mut hi = nalgebra::Vector3::repeat(f64::MIN);
    for im in model.images.values() {
        let c = im.center().coords;
        lo = lo.inf(&c);
        hi = hi.sup(&c);
    }
    if model.images.is_empty() {
        0.0
    } else {
        (hi - lo).norm()
    }
}

/// Every reference frame must keep its pose: all query trajectories of a phantom share the
/// reference's frame. `register` leaves poses bit-identical; `mapper` within 1e-6 of the extent.
fn check_reference_unchanged(
    reference_path: &Path,
    reference: &Reconstruction,
    localized: &Reconstruction,
    strategy: LocalizationStrategy,
) -> Result<f64> {
    let moved = |message: String| Error::ReferenceMoved {
        path: reference_path.to_path_buf(),
        message,
    };
    let extent = centre_extent(reference).max(f64::MIN_POSITIVE);
    let mut worst = 0.0f64;
    for (id, im) in &reference.images {
        let Some(after) = localized.images.get(id) else {
            return Err(moved(format!(
                "reference frame {} was dropped by localization",
                im.name
            )));
        };
        // COLMAP re-normalises quaternions when it reads a model (last-bit changes); beyond
        // that, registration must not touch a reference pose.
        let same_rotation = after
            .qvec
            .iter()
            .zip(&im.qvec)
            .all(|(a, b)| (a - b).abs() <= 4.0 * f64::EPSILON);
        if strategy == LocalizationStrategy::Register && !(same_rotation && after.tvec == im.tvec) {
            return Err(moved(format!(
                "reference frame {} moved during registration; the reference must stay fixed",
                im.name
            )));
        }
        worst = worst.max((after.center() - im.center()).norm() / extent);
    }
    if worst > 1e-6 {
        return Err(moved(format!(
            "reference camera centres moved by up to {worst:.2e} of the reference's extent after localization (allowed 1e-6)"
        )));
    }
    Ok(worst)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose::WorldToCamera;

    #[test]
    fn a_copy_adds_only_reference_keypoints_the_frame_does_not_match() {
        let own = vec![(0, 10), (1, 11)];
        // Copy keypoint 0 sees reference keypoint 10 again; 1 and 2 are new.
        let copy = [(0, 10), (1, 12), (2, 13)];
        let (merged, added) = merge_copy_matches(own.clone(), &copy, 100, 2).unwrap();
        assert_eq!(added, 2);
        assert_eq!(merged, vec![(0, 10), (1, 11), (101, 12), (102, 13)]);
        assert!(
            merge_copy_matches(own, &copy, 100, 3).is_none(),
            "too few new"
        );
    }

    fn frame(t_s: f64, stage: Option<LocalizationStage>) -> TrajectoryFrame {
        TrajectoryFrame {
            frame: format!("{:06}.png", (t_s * 10.0).round() as u32),
            t_s,
            localization: stage.map(|stage| Localized {
                stage,
                inliers: 50,
                quality: Quality::default(),
                world_to_camera: WorldToCamera(nalgebra::Isometry3::identity()),
                camera_to_ct: None,
            }),
        }
    }

    #[test]
    fn anchor_gap_is_the_time_to_the_nearest_reference_placed_frame() {
        use LocalizationStage::*;
        let mut frames = vec![
            frame(0.0, Some(Mapped)),
            frame(0.1, Some(Initial)),
            frame(0.2, Some(Indirect)),
            frame(0.3, None),
            frame(0.4, Some(Mapped)),
            frame(0.5, Some(Mapped)),
            frame(0.6, Some(RotationRefined)),
        ];
        set_anchor_gaps(&mut frames);
        let gaps: Vec<Option<f64>> = frames
            .iter()
            .map(|f| f.localization.and_then(|l| l.quality.anchor_gap_s))
            .collect();
        let want = [
            Some(0.1),
            Some(0.0),
            Some(0.1),
            None,
            Some(0.2),
            Some(0.1),
            Some(0.0),
        ];
        for (g, w) in gaps.iter().zip(want) {
            match (g, w) {
                (Some(g), Some(w)) => assert!((g - w).abs() < 1e-12, "{gaps:?}"),
                (None, None) => {}
                _ => panic!("{gaps:?}"),
            }
        }
        // A video placed only through query links has no anchor to measure from.
        let mut frames = vec![frame(0.0, Some(Mapped)), frame(0.1, Some(Indirect))];
        set_anchor_gaps(&mut frames);
        assert!(frames
            .iter()
            .all(|f| f.localization.unwrap().quality.anchor_gap_s.is_none()));
    }

    #[test]
    fn frame_fit_counts_inliers_and_their_reprojection_error() {
        use crate::colmap::camera::{Camera, CameraModel};
        use crate::colmap::model::{Image, Point2D, Point3D};
        let camera = Camera::new(
            CameraModel::Pinhole,
            200,
            200,
            vec![100.0, 100.0, 100.0, 100.0],
        );
        let mut model = Reconstruction::default();
        model.cameras.insert(1, camera.clone());
        let mut im = Image {
            image_id: 1,
            qvec: [1.0, 0.0, 0.0, 0.0],
            tvec: [0.0, 0.0, 0.0],
            camera_id: 1,
            name: "q/000000.png".into(),
            points2d: Vec::new(),
        };
        // Four points seen exactly, one more 2-D point without a 3-D point.
        for (k, x) in [
            [0.1, 0.2, 2.0],
            [-0.3, 0.1, 3.0],
            [0.0, 0.0, 1.5],
            [0.4, -0.2, 2.5],
        ]
        .into_iter()
        .enumerate()
        {
            let uv = camera.project(&nalgebra::Vector3::from(x)).unwrap();
            im.points2d.push(Point2D {
                xy: [uv.x, uv.y],
                point3d_id: Some(k as u64),
            });
            model.points3d.insert(
                k as u64,
                Point3D {
                    xyz: x,
                    rgb: [0; 3],
                    error: 0.0,
                    track: vec![(1, k as u32)],
                },
            );
        }
        im.points2d.push(Point2D {
            xy: [5.0, 5.0],
            point3d_id: None,
        });
        let (n, err) = frame_fit(&model, &im).unwrap();
        assert_eq!(n, 4);
        assert!(err < 1e-9, "{err}");
        // One observation 8 px off: the mean is 2 px.
        im.points2d[1].xy[0] += 8.0;
        let (n, err) = frame_fit(&model, &im).unwrap();
        assert_eq!(n, 4);
        assert!((err - 2.0).abs() < 1e-9, "{err}");
        // A point behind the camera makes the pose untrustworthy.
        model.points3d.get_mut(&0).unwrap().xyz = [0.1, 0.2, -2.0];
        assert!(frame_fit(&model, &im).unwrap().1.is_infinite());
    }
}
