//! The phantom config: one TOML file per kidney phantom (DESIGN.md §1).
//!
//! Relative paths resolve against the config file's folder. Every error names the file, the
//! key path (`query[3].video`), what was found and what was expected.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::colmap::camera::{Camera, CameraModel};
use crate::error::{Error, Result};
use crate::geometry::icp::IcpOptions;

/// The id under which the reference video's frames and artifacts live.
pub const REFERENCE_ID: &str = "reference";

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PhantomConfig {
    /// The config file this was read from (absolute).
    #[serde(skip_deserializing, default)]
    pub source: PathBuf,
    pub phantom: PhantomSection,
    pub camera: CameraSection,
    pub reference: VideoSource,
    #[serde(default)]
    pub ct: Option<CtSection>,
    #[serde(default)]
    pub query: Vec<QueryVideo>,
    #[serde(default)]
    pub video: VideoOptions,
    #[serde(default)]
    pub features: FeatureOptions,
    #[serde(default)]
    pub sift: SiftOptions,
    #[serde(default)]
    pub retrieval: RetrievalOptions,
    #[serde(default)]
    pub matching: MatchingOptions,
    #[serde(default)]
    pub mapping: MappingOptions,
    #[serde(default)]
    pub localization: LocalizationOptions,
    #[serde(default)]
    pub metrics: MetricsOptions,
    #[serde(default)]
    pub registration: IcpOptions,
    #[serde(default)]
    pub centerline: crate::anatomy::CenterlineOptions,
    #[serde(default)]
    pub anatomy: crate::anatomy::AnatomyOptions,
    #[serde(default)]
    pub evaluation: EvaluationOptions,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PhantomSection {
    pub name: String,
    /// Where every artifact of this phantom goes.
    #[serde(default = "default_workspace")]
    pub workspace: PathBuf,
}

fn default_workspace() -> PathBuf {
    PathBuf::from("workspace")
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSection {
    /// COLMAP model name, e.g. `OPENCV`.
    pub model: String,
    /// Parameters in COLMAP's order for the model, for the video's native resolution.
    pub params: Vec<f64>,
    pub width: u32,
    pub height: u32,
    /// Trust the focal length (a calibrated scope): COLMAP then keeps it fixed.
    #[serde(default = "yes")]
    pub calibrated: bool,
    #[serde(default)]
    pub fov: FovMask,
}

fn yes() -> bool {
    true
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FovMask {
    #[serde(default)]
    pub mode: FovMode,
    /// Circle centre in native video pixels (mode = "circle").
    pub center: Option<[f64; 2]>,
    /// Circle radius in native video pixels (mode = "circle").
    pub radius: Option<f64>,
    /// A mask image at the native video size, white where the image is (mode = "file").
    pub file: Option<PathBuf>,
    /// Pixels shaved off the inside of the circle's edge, in extracted-frame pixels.
    #[serde(default = "default_fov_margin")]
    pub margin_px: f64,
}

fn default_fov_margin() -> f64 {
    3.0
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FovMode {
    /// No mask: every pixel is image.
    None,
    /// A circle given by `center` and `radius`.
    Circle,
    /// Detect the field of view from the black border of the frames: a circle fitted to
    /// the border, less every pixel that is dark in all sampled frames (a disc flattened at
    /// top and bottom, a notch).
    #[default]
    Auto,
    /// A mask image (`file`), white where the image is.
    File,
}

/// A video file, or a folder of images plus the rate they were recorded at.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VideoSource {
    pub video: PathBuf,
    /// Frame rate of an image folder (required for folders, not allowed for files).
    pub image_fps: Option<f64>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CtSection {
    /// CT surface mesh in millimetres (STL, PLY or OBJ); or, instead, `segmentation`. With a
    /// segmentation this is (after loading) the surface RAUL makes from it in the workspace
    /// (`anatomy/surface.ply`).
    #[serde(default)]
    pub mesh: PathBuf,
    /// A labelmap or 3D Slicer segmentation of the collecting system (`.nrrd`, `.seg.nrrd`,
    /// `.nhdr`, `.nii`, `.nii.gz`) instead of `mesh`: RAUL meshes it (marching tetrahedra,
    /// smoothing that keeps the volume) in the workspace, in `mesh_coordinates`.
    pub segmentation: Option<PathBuf>,
    /// Which structure of `segmentation` is the collecting system: its labelmap value...
    pub label: Option<i64>,
    /// ... or its segment name in a Slicer `.seg.nrrd`. Neither: the file's only structure.
    pub segment: Option<String>,
    #[serde(default)]
    pub landmarks: Vec<Landmark>,
    /// A point on the wall at the ureter end (or on its open rim), where the centerline starts;
    /// none: the mesh's largest open boundary, else its lowest vertex (z up).
    pub ureter_origin_mm: Option<[f64; 3]>,
    /// A 3D Slicer markups file (`.mrk.json`) whose control points, by label, give landmarks'
    /// CT points (`label = ...` in a landmark instead of `ct_mm`).
    pub landmarks_file: Option<PathBuf>,
    /// The anatomical coordinate system of the mesh and of `ct_mm`: `ras` (3D Slicer's
    /// internal frame, the default) or `lps` (DICOM's, and Slicer's default for exported
    /// models since 4.11). Markups points are converted into it.
    #[serde(default)]
    pub mesh_coordinates: AnatomicalFrame,
}

/// Anatomical coordinate systems: RAS (x right, y anterior, z superior) and LPS (x left,
/// y posterior, z superior); one is the other with x and y negated.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AnatomicalFrame {
    #[default]
    Ras,
    Lps,
}

/// A landmark pair for the CT registration (picked by a person): a point of the reference
/// model — the camera centre of a reference frame, or a model point — and the same point in
/// the CT, given in mm or as a control point of `ct.landmarks_file`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Landmark {
    /// Name of a reference frame, e.g. `000042.png`: its camera centre.
    pub frame: Option<String>,
    /// A point in the reference model's frame (model units), instead of `frame`.
    pub model_xyz: Option<[f64; 3]>,
    /// The CT point (mm, `ct.mesh_coordinates`).
    pub ct_mm: Option<[f64; 3]>,
    /// The label of a control point of `ct.landmarks_file`, instead of `ct_mm`.
    pub label: Option<String>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct QueryVideo {
    pub id: String,
    pub video: PathBuf,
    pub image_fps: Option<f64>,
    pub participant: String,
    /// Skill group, e.g. `expert`, `high_pgy`, `low_pgy`.
    pub group: String,
    /// NDI EM tracking export of this video, if any.
    pub em: Option<PathBuf>,
    /// EM time = video time + offset (seconds).
    #[serde(default)]
    pub em_time_offset_s: f64,
    /// This query's own SIFT detection settings over `[sift]` (e.g. a lower
    /// `peak_threshold` for a dark video). Only what leaves the descriptors comparable with
    /// the reference's can differ.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sift: Option<QuerySift>,
}

/// The `[sift]` settings a query may change without rebuilding the reference: detection
/// only. `upright`, `estimate_affine_shape` and `domain_size_pooling` change what a
/// descriptor is, so a query's could not be matched to the reference's; they stay global.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct QuerySift {
    pub peak_threshold: Option<f64>,
    pub edge_threshold: Option<f64>,
    pub max_num_features: Option<u32>,
    pub first_octave: Option<i32>,
    pub num_octaves: Option<u32>,
}

impl QuerySift {
    /// `base` with these overrides.
    pub fn apply(&self, base: &SiftOptions) -> SiftOptions {
        SiftOptions {
            peak_threshold: self.peak_threshold.unwrap_or(base.peak_threshold),
            edge_threshold: self.edge_threshold.unwrap_or(base.edge_threshold),
            max_num_features: self.max_num_features.unwrap_or(base.max_num_features),
            first_octave: self.first_octave.unwrap_or(base.first_octave),
            num_octaves: self.num_octaves.unwrap_or(base.num_octaves),
            ..base.clone()
        }
    }
}

impl QueryVideo {
    pub fn source(&self) -> VideoSource {
        VideoSource {
            video: self.video.clone(),
            image_fps: self.image_fps,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VideoOptions {
    /// Frames per second extracted from every video. An image folder's images are all taken
    /// (at its `image_fps`) unless `fps` is given here.
    pub fps: f64,
    /// Whether the config gave `fps` (not serialized: stages hash the rate they use).
    #[serde(skip)]
    pub fps_given: bool,
    /// Longest side of extracted frames; larger frames are scaled down.
    pub max_side: Option<u32>,
    /// `[x, y, width, height]` in native pixels, applied before scaling.
    pub crop: Option<[u32; 4]>,
    /// Use a video that decodes to fewer frames than its container's duration promises (a
    /// truncated or damaged file is refused otherwise). Only written to stage records when set.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub accept_early_end: bool,
}

impl Default for VideoOptions {
    fn default() -> Self {
        VideoOptions {
            fps: 10.0,
            fps_given: false,
            max_side: None,
            crop: None,
            accept_early_end: false,
        }
    }
}

/// `[sift] query_first_octave`: a number, or `"auto"`: 0 (no doubled image) when the
/// reference's frames have at least [`QueryFirstOctave::AUTO_MIN_KEYPOINTS`] keypoints per
/// frame at the scales octave 0 detects (σ ≥ [`QueryFirstOctave::OCTAVE0_MIN_SCALE_PX`]),
/// else the reference's own first octave. Small or smooth frames need the doubled image to
/// have enough features to match; larger ones do not, and skip its cost.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum QueryFirstOctave {
    #[default]
    Auto,
    Fixed(i32),
}

impl QueryFirstOctave {
    /// Keypoints per reference frame (at octave-0 scales) above which queries skip the
    /// doubled image. Measured: the tiny phantom's 192² frames keep 128 (queries at octave 0
    /// lose frames plain SfM holds), the bench's 320² frames 336 (octave 0 localizes 1.3
    /// points more, 3x faster); the demo's 282.
    pub const AUTO_MIN_KEYPOINTS: f64 = 200.0;
    /// The smallest scale (px) of the keypoints an extraction from octave 0 finds (measured
    /// on the bench reference: 95% of them are above 1.86 px; extraction from octave -1
    /// finds 336 per frame above 1.8 px where octave 0 alone finds 333).
    pub const OCTAVE0_MIN_SCALE_PX: f32 = 1.8;

    pub fn is_auto(&self) -> bool {
        matches!(self, QueryFirstOctave::Auto)
    }
}

impl Serialize for QueryFirstOctave {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        match self {
            QueryFirstOctave::Auto => s.serialize_str("auto"),
            QueryFirstOctave::Fixed(v) => s.serialize_i32(*v),
        }
    }
}

impl<'de> Deserialize<'de> for QueryFirstOctave {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Raw {
            Number(i64),
            Text(String),
        }
        match Raw::deserialize(d)? {
            Raw::Number(v) => i32::try_from(v)
                .map(QueryFirstOctave::Fixed)
                .map_err(|_| serde::de::Error::custom(format!("{v} is not an octave"))),
            Raw::Text(t) if t == "auto" => Ok(QueryFirstOctave::Auto),
            Raw::Text(t) => Err(serde::de::Error::custom(format!(
                "expected \"auto\" or an octave number, found \"{t}\""
            ))),
        }
    }
}

/// Which features every video of the phantom gets (the reference and its queries alike).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Extractor {
    /// COLMAP's CPU SIFT (`[sift]`), 128 bytes per descriptor.
    #[default]
    Sift,
    /// XFeat in Rust (`features::xfeat`, weights from `raul models fetch`), 64 signed bytes.
    Xfeat,
}

/// `[features]`: the extractor, and XFeat's options (`[sift]` holds SIFT's).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FeatureOptions {
    pub extractor: Extractor,
    /// XFeat: keypoints kept per frame, the best by score (the package's `top_k`).
    pub xfeat_top_k: usize,
    /// XFeat: keypoint-heatmap threshold of a detection (the package's 0.05).
    pub xfeat_detection_threshold: f32,
    /// XFeat: the ratio test of its descriptor matching (`[matching] max_ratio` is SIFT's):
    /// XFeat's 64-dimensional descriptors have closer second neighbours than SIFT's, and its
    /// own matcher uses none (mutual nearest neighbours only). 0.9: on the tiny phantom (seed
    /// 7) SIFT's 0.8 left 358 of 1748 reference pairs with 20 raw matches and 40 of 132
    /// frames registered, 0.9 971 pairs and 132 frames.
    pub xfeat_max_ratio: f64,
    /// XFeat: the smallest cosine similarity of a match (0.82, as the package's own matcher).
    /// On the tiny phantom's 192-pixel frames 0.9 drops most wrong loop closures (44 of 595
    /// verified reference pairs → 2 of 483) but also the reference's cohesion (81 of 132
    /// frames registered), so 0.82 stays.
    pub xfeat_min_similarity: f64,
}

impl Default for FeatureOptions {
    fn default() -> Self {
        let x = crate::features::xfeat::XFeatOptions::default();
        FeatureOptions {
            extractor: Extractor::Sift,
            xfeat_top_k: x.top_k,
            xfeat_detection_threshold: x.detection_threshold,
            xfeat_max_ratio: 0.9,
            xfeat_min_similarity: 0.82,
        }
    }
}

/// What the feature stages' records hash: `[sift]` alone while the extractor is SIFT (so
/// workspaces from before `[features]` stay up to date), `[features]` once it is XFeat.
#[derive(Debug, Clone, Copy, Serialize)]
#[serde(untagged)]
pub enum FeaturesKey<'a> {
    Sift(&'a SiftOptions),
    Xfeat(&'a FeatureOptions),
}

/// What the matching stages' records hash: `[matching]` alone while the extractor is SIFT
/// (workspaces from before `[features]` stay up to date), with the descriptor matching that
/// XFeat's own options give once it is XFeat.
#[derive(Debug, Clone, Copy, Serialize)]
#[serde(untagged)]
pub enum MatchingKey<'a> {
    Sift(&'a MatchingOptions),
    Xfeat(&'a MatchingOptions, crate::features::matching::MatchOptions),
}

impl FeatureOptions {
    pub fn xfeat(&self) -> crate::features::xfeat::XFeatOptions {
        crate::features::xfeat::XFeatOptions {
            top_k: self.xfeat_top_k,
            detection_threshold: self.xfeat_detection_threshold,
        }
    }

    fn check(&self) -> std::result::Result<(), Invalid> {
        extractor_built(self.extractor, crate::features::xfeat::BUILT)?;
        if self.xfeat_top_k == 0 {
            return Err(invalid(
                "features.xfeat_top_k",
                "expected a count > 0 (default 4096)",
            ));
        }
        if !(self.xfeat_detection_threshold > 0.0 && self.xfeat_detection_threshold < 1.0) {
            return Err(invalid(
                "features.xfeat_detection_threshold",
                "expected a number in (0, 1) (default 0.05)",
            ));
        }
        if !(self.xfeat_max_ratio > 0.0 && self.xfeat_max_ratio <= 1.0) {
            return Err(invalid(
                "features.xfeat_max_ratio",
                "expected a number in (0, 1] (default 0.9)",
            ));
        }
        if !(self.xfeat_min_similarity > -1.0 && self.xfeat_min_similarity < 1.0) {
            return Err(invalid(
                "features.xfeat_min_similarity",
                "expected a cosine similarity in (-1, 1) (default 0.82)",
            ));
        }
        Ok(())
    }
}

/// An extractor this build can run (`built`: whether it has XFeat's network).
fn extractor_built(extractor: Extractor, built: bool) -> std::result::Result<(), Invalid> {
    if extractor == Extractor::Xfeat && !built {
        return Err(invalid(
            "features.extractor",
            format!(
                "\"xfeat\" needs XFeat's network, but {}",
                crate::features::xfeat::NOT_BUILT
            ),
        ));
    }
    Ok(())
}

/// COLMAP `SiftExtraction.*`. The default `peak_threshold` is RAUL's, not COLMAP's: on
/// endoscope-like frames COLMAP's 0.00667 finds ~35 keypoints and no model forms.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SiftOptions {
    pub peak_threshold: f64,
    pub edge_threshold: f64,
    pub max_num_features: u32,
    /// The reference's first octave (-1: the image doubled first, the most and the most
    /// precise small features; the reference is built once, so it can afford them).
    pub first_octave: i32,
    /// The query videos' first octave (a query's own `sift.first_octave` overrides it):
    /// `"auto"` (default) or a number. 0 skips the doubled image: about a third of the
    /// keypoints, about 3x faster extraction and matching; `"auto"` takes it when the
    /// reference's frames keep enough keypoints without it (see [`QueryFirstOctave`]).
    /// Omitted from the stage records at its default, so references built before it
    /// existed stay up to date.
    #[serde(skip_serializing_if = "QueryFirstOctave::is_auto")]
    pub query_first_octave: QueryFirstOctave,
    pub num_octaves: u32,
    pub upright: bool,
    pub estimate_affine_shape: bool,
    pub domain_size_pooling: bool,
    /// -1 = all cores.
    pub num_threads: i32,
}

impl Default for SiftOptions {
    fn default() -> Self {
        SiftOptions {
            peak_threshold: 0.002,
            edge_threshold: 10.0,
            max_num_features: 8192,
            first_octave: -1,
            query_first_octave: QueryFirstOctave::Auto,
            num_octaves: 4,
            upright: false,
            estimate_affine_shape: false,
            domain_size_pooling: false,
            num_threads: -1,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RetrievalOptions {
    /// Consecutive frames matched to each frame.
    pub temporal_window: u32,
    /// Visual words of the vocabulary trained on the reference.
    pub vocabulary_size: u32,
    /// Reference frames retrieved for each query frame.
    pub top_k: u32,
    /// Extra non-consecutive frames of the same video retrieved for each frame.
    pub top_k_same_video: u32,
    /// For query videos: consecutive query frames matched to each query frame.
    pub query_temporal_window: u32,
    /// For query videos: extra non-consecutive query frames retrieved for each query frame.
    pub query_top_k_same_video: u32,
}

impl Default for RetrievalOptions {
    fn default() -> Self {
        RetrievalOptions {
            temporal_window: 10,
            vocabulary_size: 1024,
            top_k: 10,
            top_k_same_video: 5,
            query_temporal_window: 10,
            query_top_k_same_video: 5,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MatchingOptions {
    /// Lowe ratio test.
    pub max_ratio: f64,
    pub mutual: bool,
    /// Pairs with fewer raw matches are neither written nor verified. Measured on the demo
    /// phantom's p01 query (800 pairs): none of the pairs with 15–19 raw matches verified,
    /// and each cost a full RANSAC run.
    pub min_num_matches: u32,
    /// Verified matches (inliers) a pair needs to count (COLMAP `SiftMatching.min_num_inliers`
    /// and `Mapper.min_num_matches`).
    pub min_num_inliers: u32,
    /// Geometric verification (COLMAP `SiftMatching.*`).
    pub max_error_px: f64,
    /// RANSAC trials per model at most. Pairs that verify stop far earlier; the ones that do
    /// not run them all. Measured on demo p01 (678 pairs): 20000 → 2000 trials verified the
    /// same 553 pairs (62758 vs 62746 inliers) in 64% of the time.
    pub max_num_trials: u32,
    pub min_inlier_ratio: f64,
    /// Who verifies the raw matches: `raul` (one epipolar model per pair, in Rust) or
    /// `colmap` (`matches_importer`: essential, fundamental and homography per pair).
    pub verifier: Verifier,
    /// `colmap` verifier only: verification runs as this many single-threaded COLMAP processes on fixed parts of the
    /// pair list, side by side. COLMAP's own threads draw RANSAC samples in an order that
    /// depends on timing, so its result (and every model built on it) changes from run to
    /// run; single-threaded parts do not. The result depends on this number, not on the cores.
    pub verification_jobs: u32,
}

impl Default for MatchingOptions {
    fn default() -> Self {
        MatchingOptions {
            max_ratio: 0.8,
            mutual: true,
            min_num_matches: 20,
            min_num_inliers: 15,
            max_error_px: 4.0,
            max_num_trials: 2000,
            min_inlier_ratio: 0.1,
            verifier: Verifier::Raul,
            verification_jobs: 2,
        }
    }
}

/// COLMAP `Mapper.*` for structure from motion (reference and baseline). RAUL's defaults
/// suit the small baselines of a scope moving along a lumen.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MappingOptions {
    /// Triangulation angle of the initial pair (COLMAP: 16°, too strict for a lumen).
    pub init_min_tri_angle_deg: f64,
    /// Inliers a frame needs to register (COLMAP: 30).
    pub abs_pose_min_num_inliers: u32,
    /// Smallest model kept (frames).
    pub min_model_size: u32,
    /// Images in COLMAP's local bundle adjustment (COLMAP's 6). Measured on the demo
    /// reference: 20 images (with `ba_global_ratio` 1.05) took 4x the mapping time for the
    /// same centre accuracy; more may still hold the scale of a reference that drifts.
    pub ba_local_num_images: u32,
    /// Global bundle adjustment after the model grew by this ratio (COLMAP's 1.1). 1.4:
    /// bench seed 1 phantom 1's reference mapped in 202 s instead of 270 s (0.75), its p01 and
    /// p02 localized against it at 83.3 / 75.6% and 0.384 / 0.488 mm EM RMSE against 82.8 /
    /// 75.5% and 0.392 / 0.460 mm (same session); the demo reference's database 102 s
    /// instead of 168 s (0.61), the demo's queries' coverage the same to the digit and their
    /// EM error +0.00–0.01 mm (session 17).
    pub ba_global_ratio: f64,
    /// Local bundle adjustments after each registered image: COLMAP's 2 adjusts again when
    /// the first one filtered many observations. Measured on the demo reference (seed 1, its
    /// database mapped alone): 1 took 0.85 of the mapping time (111.7 s vs 131.8 s), camera
    /// centres 0.140 mm RMSE against the truth vs 0.141 mm.
    pub ba_local_max_refinements: u32,
}

impl Default for MappingOptions {
    fn default() -> Self {
        MappingOptions {
            init_min_tri_angle_deg: 4.0,
            abs_pose_min_num_inliers: 15,
            min_model_size: 10,
            ba_local_num_images: 6,
            ba_global_ratio: 1.4,
            ba_local_max_refinements: 1,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Verifier {
    /// `features::verify`: a seven-point LO-RANSAC fundamental matrix on normalised
    /// keypoints, parallel over pairs, reproducible for any number of threads.
    Raul,
    /// `colmap matches_importer --match_type pairs`.
    Colmap,
}

/// Who triangulates between two registration rounds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Triangulator {
    /// RAUL, for the newly registered frames only (`colmap::triangulate`).
    Raul,
    /// COLMAP's `point_triangulator`, which re-triangulates the whole model every round.
    Colmap,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LocalizationStrategy {
    /// `register`, then the mapper continues from its result with every registered frame
    /// fixed (reference and query), so it crosses stretches the reference does not see by
    /// triangulating after every frame, as plain SfM does (DESIGN.md §4).
    Extend,
    /// Rounds of `image_registrator` + `point_triangulator` (reference untouched).
    Register,
    /// `mapper --Mapper.fix_existing_images 1` from the reference model, then re-aligned to
    /// the reference.
    Mapper,
}

impl LocalizationStrategy {
    pub const ALL: [LocalizationStrategy; 3] = [
        LocalizationStrategy::Extend,
        LocalizationStrategy::Register,
        LocalizationStrategy::Mapper,
    ];

    /// The name used in the config and in variant folders.
    pub fn as_str(self) -> &'static str {
        match self {
            LocalizationStrategy::Extend => "extend",
            LocalizationStrategy::Register => "register",
            LocalizationStrategy::Mapper => "mapper",
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LocalizationOptions {
    pub strategy: LocalizationStrategy,
    /// Registration rounds at most (`register` and `extend`).
    pub max_rounds: u32,
    /// Who adds the points of a round's newly registered frames for the next round.
    pub triangulator: Triangulator,
    pub rotation_refinement: bool,
    /// Query frames with fewer verified matches to any reference frame get rotated copies.
    pub rotation_min_reference_matches: u32,
    /// Clockwise rotations of those copies (90, 180 or 270).
    pub rotation_angles_deg: Vec<u32>,
    /// 2D–3D inliers a frame needs to be localized (COLMAP `Mapper.abs_pose_min_num_inliers`);
    /// unset: `mapping.abs_pose_min_num_inliers`, so that the localization and the plain-SfM
    /// baseline are judged by one rule (see [`PhantomConfig::localization_min_inliers`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub min_num_inliers: Option<u32>,
    /// A localized frame whose mean reprojection error (pixels, over its inliers) is larger
    /// is left unlocalized: its pose is not trusted.
    pub max_reprojection_error_px: f64,
}

impl Default for LocalizationOptions {
    fn default() -> Self {
        LocalizationOptions {
            strategy: LocalizationStrategy::Extend,
            max_rounds: 5,
            triangulator: Triangulator::Raul,
            rotation_refinement: true,
            rotation_min_reference_matches: 30,
            rotation_angles_deg: vec![180],
            min_num_inliers: None,
            max_reprojection_error_px: 4.0,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MetricsOptions {
    /// Uniform rate the trajectory is resampled to before differentiation.
    pub resample_hz: f64,
    /// Gaps longer than this split the trajectory; shorter ones are interpolated. 5 s, chosen
    /// by measurement (README, "How much lost frames move the metrics"): bridging only ever
    /// brought the metrics closer to the truth, and 5 s covers the stretches RAUL loses.
    pub max_gap_s: f64,
    /// Faster moves are implausible and rejected (counted).
    pub max_speed_mm_s: f64,
    /// Zero-phase low-pass cut-off before differentiation; none = no filter.
    pub lowpass_hz: Option<f64>,
    /// Butterworth order of one pass of that filter (even: 2, 4, 6 or 8).
    pub lowpass_order: u32,
}

impl Default for MetricsOptions {
    fn default() -> Self {
        MetricsOptions {
            resample_hz: 30.0,
            max_gap_s: 5.0,
            max_speed_mm_s: 150.0,
            lowpass_hz: None,
            lowpass_order: 4,
        }
    }
}

/// Accuracy against EM tracking (`raul evaluate`, DESIGN.md §6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvaluationOptions {
    /// The scope's sensor among the export's tools: part of its port label, tool id or serial
    /// number (case-insensitive); none: the export must have one tool.
    pub em_tool: Option<String>,
    /// Sample times: `auto` (the time column if any, else frame / em_rate_hz), `column`, `frame`.
    pub em_time: crate::evaluation::em::EmTimeSource,
    /// Tracker rate for times from frame numbers (NDI Aurora: 40 Hz).
    pub em_rate_hz: f64,
    /// A frame is paired with the EM samples around its EM time only if both are this close.
    pub max_time_diff_s: f64,
    /// Also estimate the time offset from the speed profiles and report it next to the
    /// configured one (the configured one is used).
    pub estimate_offset: bool,
    /// The estimate is searched within the configured offset ± this (s).
    pub offset_search_s: f64,
}

impl Default for EvaluationOptions {
    fn default() -> Self {
        EvaluationOptions {
            em_tool: None,
            em_time: Default::default(),
            em_rate_hz: 40.0,
            max_time_diff_s: 0.05,
            estimate_offset: true,
            offset_search_s: 5.0,
        }
    }
}

impl PhantomConfig {
    /// Read, validate and resolve a phantom config.
    pub fn load(path: &Path) -> Result<PhantomConfig> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| Error::input(path, format!("cannot read the phantom config: {e}")))?;
        let source = std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf());
        Self::from_toml(&text, &source)
    }

    /// Parse `text` as if it were the file `source` (paths resolve against its folder).
    ///
    /// A key of an earlier version is refused like any unknown key, with what replaced it.
    pub fn from_toml(text: &str, source: &Path) -> Result<PhantomConfig> {
        let de = toml::Deserializer::new(text);
        let mut config: PhantomConfig = serde_path_to_error::deserialize(de).map_err(|e| {
            let key = e.path().to_string();
            let inner = e.inner();
            let mut message = plain_types(inner.message().trim());
            for (old, hint) in REPLACED_KEYS {
                if message.starts_with(&format!("unknown field `{old}`")) {
                    message = format!("{message}; {hint}");
                }
            }
            if let Some(span) = inner.span() {
                let line = text[..span.start.min(text.len())].matches('\n').count() + 1;
                message = format!("{message} (line {line})");
            }
            let key = if key == "." {
                "(top level)".to_string()
            } else {
                key
            };
            Error::config(source, key, message)
        })?;
        config.source = source.to_path_buf();
        config.video.fps_given = text
            .parse::<toml::Table>()
            .ok()
            .and_then(|t| t.get("video")?.as_table()?.get("fps").cloned())
            .is_some();
        config.resolve_and_validate()?;
        Ok(config)
    }

    pub fn dir(&self) -> &Path {
        self.source.parent().unwrap_or(Path::new("."))
    }

    fn err(&self, key: &str, message: impl Into<String>) -> Error {
        Error::config(&self.source, key, message)
    }

    fn resolve_and_validate(&mut self) -> Result<()> {
        let dir = self.dir().to_path_buf();
        let home = std::env::var_os("HOME").map(PathBuf::from);
        let resolve = |p: &Path| -> PathBuf {
            let p = expand_home(p, home.as_deref());
            if p.is_absolute() {
                p
            } else {
                dir.join(p)
            }
        };

        if self.phantom.name.trim().is_empty() {
            return Err(self.err("phantom.name", "expected a non-empty name"));
        }
        self.phantom.workspace = resolve(&self.phantom.workspace);

        self.camera()?;
        self.validate_fov()?;
        if let Some(f) = self.camera.fov.file.as_deref().map(resolve) {
            self.check_file("camera.fov.file", &f)?;
            self.camera.fov.file = Some(f);
        }

        self.reference.video = resolve(&self.reference.video);
        let reference = self.reference.clone();
        self.check_source("reference", &reference)?;

        let workspace = self.phantom.workspace.clone();
        let source = self.source.clone();
        if let Some(ct) = &mut self.ct {
            let err = |key: &str, message: &str| Error::config(&source, key, message);
            match (&ct.segmentation, ct.mesh.as_os_str().is_empty()) {
                (Some(_), false) => {
                    return Err(err(
                        "ct.segmentation",
                        "give either ct.mesh (a surface) or ct.segmentation (a labelmap RAUL meshes), not both",
                    ))
                }
                (None, true) => {
                    return Err(err(
                        "ct.mesh",
                        "expected the CT surface mesh (STL, PLY or OBJ, mm) or ct.segmentation (a labelmap: .nrrd, .seg.nrrd, .nii, .nii.gz)",
                    ))
                }
                (Some(seg), true) => {
                    ct.segmentation = Some(resolve(seg));
                    ct.mesh = crate::workspace::Workspace::new(&workspace).ct_surface_ply();
                }
                (None, false) => {
                    if ct.label.is_some() || ct.segment.is_some() {
                        let key = if ct.label.is_some() { "ct.label" } else { "ct.segment" };
                        return Err(err(key, "only for ct.segmentation (a mesh has no labels)"));
                    }
                    ct.mesh = resolve(&ct.mesh);
                }
            }
            if ct.label.is_some() && ct.segment.is_some() {
                return Err(err(
                    "ct.segment",
                    "give ct.label (a labelmap value) or ct.segment (a segment name), not both",
                ));
            }
            ct.landmarks_file = ct.landmarks_file.as_deref().map(resolve);
        }
        self.check_ct()?;

        self.resolve_queries(&resolve)?;

        let (width, height) = (self.camera.width, self.camera.height);
        let at = |r: std::result::Result<(), Invalid>| {
            r.map_err(|(key, message)| self.err(&key, message))
        };
        at(self.video.check(width, height))?;
        at(self.features.check())?;
        at(self.sift.check())?;
        at(self.matching.check())?;
        at(self.retrieval.check())?;
        at(self.mapping.check())?;
        at(self.localization.check())?;
        at(self.metrics.check())?;
        at(self.anatomy.check())?;
        at(self
            .registration
            .check()
            .map_err(|(key, m)| invalid(format!("registration.{key}"), m)))?;
        at(self.evaluation.check())?;
        at(self.centerline.check())?;
        Ok(())
    }

    /// `[ct]`: the mesh and landmarks file exist, every landmark pairs one model point with
    /// one CT point.
    fn check_ct(&self) -> Result<()> {
        if let Some(ct) = &self.ct {
            match &ct.segmentation {
                Some(seg) => self.check_file("ct.segmentation", seg)?,
                None => self.check_file("ct.mesh", &ct.mesh)?,
            }
            if ct
                .ureter_origin_mm
                .is_some_and(|o| o.iter().any(|v| !v.is_finite()))
            {
                return Err(self.err("ct.ureter_origin_mm", "expected three finite numbers (mm)"));
            }
            if let Some(f) = &ct.landmarks_file {
                self.check_file("ct.landmarks_file", f)?;
            }
            for (i, l) in ct.landmarks.iter().enumerate() {
                let key = |k: &str| format!("ct.landmarks[{i}].{k}");
                match (&l.frame, &l.model_xyz) {
                    (Some(_), Some(_)) => {
                        return Err(self.err(
                            &key("model_xyz"),
                            "give either frame (a reference frame's camera centre) or model_xyz, not both",
                        ))
                    }
                    (None, None) => {
                        return Err(self.err(
                            &key("frame"),
                            "expected the name of a reference frame (e.g. \"000042.png\") or a model point model_xyz = [x, y, z]",
                        ))
                    }
                    (Some(f), None) if f.trim().is_empty() => {
                        return Err(self.err(&key("frame"), "expected a frame name, e.g. \"000042.png\""))
                    }
                    (None, Some(p)) if p.iter().any(|v| !v.is_finite()) => {
                        return Err(self.err(&key("model_xyz"), "expected three finite numbers"))
                    }
                    _ => {}
                }
                match (&l.ct_mm, &l.label) {
                    (Some(_), Some(_)) => {
                        return Err(self.err(
                            &key("label"),
                            "give either ct_mm or the label of a control point of ct.landmarks_file, not both",
                        ))
                    }
                    (None, None) => {
                        return Err(self.err(
                            &key("ct_mm"),
                            "expected the CT point ct_mm = [x, y, z] (mm) or the label of a control point of ct.landmarks_file",
                        ))
                    }
                    (Some(p), None) if p.iter().any(|v| !v.is_finite()) => {
                        return Err(self.err(&key("ct_mm"), "expected three finite numbers (mm)"))
                    }
                    (None, Some(_)) if ct.landmarks_file.is_none() => {
                        return Err(self.err(
                            &key("label"),
                            "a label needs ct.landmarks_file (a 3D Slicer .mrk.json) to look it up in",
                        ))
                    }
                    _ => {}
                }
            }
        }

        Ok(())
    }

    /// `[[query]]`: paths resolved, ids unique folder names, groups normalised, sources and EM
    /// exports present, SIFT overrides sane.
    fn resolve_queries(&mut self, resolve: &dyn Fn(&Path) -> PathBuf) -> Result<()> {
        let mut ids: HashMap<String, String> = HashMap::new();
        for i in 0..self.query.len() {
            let q = &mut self.query[i];
            q.video = resolve(&q.video);
            q.em = q.em.as_deref().map(resolve);
            let q = self.query[i].clone();
            check_id(&q.id).map_err(|m| self.err(&format!("query[{i}].id"), m))?;
            if q.id.eq_ignore_ascii_case(REFERENCE_ID) {
                return Err(self.err(
                    &format!("query[{i}].id"),
                    format!("\"{REFERENCE_ID}\" is the reference video's id; pick another"),
                ));
            }
            // Ids name folders: `p01` and `P01` are one folder on a case-insensitive disk.
            if let Some(earlier) = ids.insert(q.id.to_ascii_lowercase(), q.id.clone()) {
                let why = if earlier == q.id {
                    String::new()
                } else {
                    format!(" (as \"{earlier}\": ids that differ only in case name the same folder on many disks)")
                };
                return Err(self.err(
                    &format!("query[{i}].id"),
                    format!(
                        "\"{}\" is used by an earlier query{why}; ids must be unique",
                        q.id
                    ),
                ));
            }
            if q.participant.trim().is_empty() {
                return Err(self.err(
                    &format!("query[{i}].participant"),
                    "expected a non-empty id",
                ));
            }
            check_id(&q.group).map_err(|m| {
                self.err(
                    &format!("query[{i}].group"),
                    format!("{m} (e.g. expert, high_pgy, low_pgy)"),
                )
            })?;
            let group =
                normalise_group(&q.group).map_err(|m| self.err(&format!("query[{i}].group"), m))?;
            self.query[i].group = group;
            self.check_source(&format!("query[{i}]"), &q.source())?;
            if let Some(em) = &q.em {
                self.check_file(&format!("query[{i}].em"), em)?;
            }
            if !q.em_time_offset_s.is_finite() {
                return Err(self.err(
                    &format!("query[{i}].em_time_offset_s"),
                    "expected a finite number",
                ));
            }
        }

        for (i, q) in self.query.iter().enumerate() {
            let Some(o) = &q.sift else { continue };
            if o.peak_threshold.is_some_and(|t| t.is_nan() || t <= 0.0) {
                return Err(self.err(
                    &format!("query[{i}].sift.peak_threshold"),
                    "expected a number > 0",
                ));
            }
            if o.max_num_features == Some(0) {
                return Err(self.err(
                    &format!("query[{i}].sift.max_num_features"),
                    "expected a count > 0",
                ));
            }
        }
        Ok(())
    }

    fn validate_fov(&self) -> Result<()> {
        let fov = &self.camera.fov;
        if fov.mode == FovMode::Circle {
            let Some([cx, cy]) = fov.center else {
                return Err(self.err(
                    "camera.fov.center",
                    "mode = \"circle\" needs center = [x, y] (native pixels)",
                ));
            };
            let Some(r) = fov.radius else {
                return Err(self.err(
                    "camera.fov.radius",
                    "mode = \"circle\" needs a radius (native pixels)",
                ));
            };
            if !(r > 0.0 && cx.is_finite() && cy.is_finite()) {
                return Err(self.err(
                    "camera.fov.radius",
                    format!("expected a radius > 0, found {r}"),
                ));
            }
            let (w, h) = (f64::from(self.camera.width), f64::from(self.camera.height));
            if !(0.0..=w).contains(&cx) || !(0.0..=h).contains(&cy) {
                return Err(self.err(
                    "camera.fov.center",
                    format!("[{cx}, {cy}] is outside the {w}x{h} image (native pixels, camera.width x camera.height)"),
                ));
            }
            // A disc flattened at top and bottom is usual (the circle leaves the image there);
            // one that covers every corner masks nothing: given for another resolution?
            let corner = [(0.0, 0.0), (w, 0.0), (0.0, h), (w, h)]
                .iter()
                .map(|(x, y)| ((x - cx) * (x - cx) + (y - cy) * (y - cy)).sqrt())
                .fold(0.0, f64::max);
            if r >= corner {
                return Err(self.err(
                    "camera.fov.radius",
                    format!("{r} covers the whole {w}x{h} image (its farthest corner is {corner:.1} px from the centre), so it masks nothing; expected the radius of the endoscope's disc in native pixels, or mode = \"none\""),
                ));
            }
        } else if fov.center.is_some() || fov.radius.is_some() {
            return Err(self.err(
                "camera.fov",
                "center and radius are only used with mode = \"circle\"",
            ));
        }
        match (&fov.file, fov.mode) {
            (None, FovMode::File) => {
                return Err(self.err(
                    "camera.fov.file",
                    "mode = \"file\" needs file = \"mask.png\" (white where the image is, at the native video size)",
                ))
            }
            (Some(_), m) if m != FovMode::File => {
                return Err(self.err(
                    "camera.fov.file",
                    "a mask file is only used with mode = \"file\"",
                ))
            }
            _ => {}
        }
        if fov.margin_px.is_nan() || fov.margin_px < 0.0 {
            return Err(self.err("camera.fov.margin_px", "expected a number >= 0"));
        }
        Ok(())
    }

    /// The camera as configured (native video resolution).
    pub fn camera(&self) -> Result<Camera> {
        let c = &self.camera;
        let model = CameraModel::from_name(&c.model).ok_or_else(|| {
            self.err(
                "camera.model",
                format!(
                    "unknown COLMAP camera model \"{}\"; expected one of {}",
                    c.model,
                    CameraModel::all_names()
                ),
            )
        })?;
        if c.params.len() != model.num_params() {
            return Err(self.err(
                "camera.params",
                format!(
                    "{} takes {} parameters ({}), found {}",
                    model.name(),
                    model.num_params(),
                    model.param_names().join(", "),
                    c.params.len()
                ),
            ));
        }
        if c.params.iter().any(|p| !p.is_finite()) {
            return Err(self.err("camera.params", "expected finite numbers"));
        }
        if c.width == 0 || c.height == 0 {
            return Err(self.err("camera.width", "expected width and height > 0 pixels"));
        }
        let cam = Camera::new(model, c.width, c.height, c.params.clone());
        let (fx, fy, _, _) = cam.pinhole();
        if !(fx > 0.0 && fy > 0.0) {
            return Err(self.err("camera.params", "expected positive focal lengths"));
        }
        Ok(cam)
    }

    fn check_file(&self, key: &str, path: &Path) -> Result<()> {
        if !path.is_file() {
            let what = if path.exists() {
                "is not a file"
            } else {
                "does not exist"
            };
            return Err(self.err(key, format!("{} {what}", path.display())));
        }
        Ok(())
    }

    fn check_source(&self, key: &str, source: &VideoSource) -> Result<()> {
        let path = &source.video;
        if let Some((dir, pattern)) = crate::video::image_folder(path) {
            crate::video::list_images(&dir, pattern.as_deref())
                .map_err(|e| self.err(&format!("{key}.video"), e.to_string()))?;
            match source.image_fps {
                Some(f) if f.is_finite() && f > 0.0 => Ok(()),
                Some(f) => Err(self.err(
                    &format!("{key}.image_fps"),
                    format!("expected a frame rate > 0, found {f}"),
                )),
                None => Err(self.err(
                    &format!("{key}.image_fps"),
                    format!(
                        "{} is a folder of images: give the rate it was recorded at (image_fps)",
                        path.display()
                    ),
                )),
            }
        } else if path.is_file() {
            if source.image_fps.is_some() {
                return Err(self.err(
                    &format!("{key}.image_fps"),
                    "only for a folder of images; a video file has its own frame rate",
                ));
            }
            Ok(())
        } else {
            Err(self.err(
                &format!("{key}.video"),
                format!("{} does not exist", path.display()),
            ))
        }
    }

    /// Every video of the phantom by id: the reference first, then the queries.
    pub fn video_ids(&self) -> Vec<&str> {
        std::iter::once(REFERENCE_ID)
            .chain(self.query.iter().map(|q| q.id.as_str()))
            .collect()
    }

    /// The query with this id, or an input error that lists the queries.
    pub fn query_by_id(&self, id: &str) -> Result<&QueryVideo> {
        self.query.iter().find(|q| q.id == id).ok_or_else(|| {
            Error::input(
                &self.source,
                format!(
                    "no query with id \"{id}\"; the queries are: {}",
                    self.query
                        .iter()
                        .map(|q| q.id.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            )
        })
    }

    /// The extractor and its options, as `features::extract` takes them.
    pub fn extraction(&self) -> crate::features::extract::Extraction<'_> {
        crate::features::extract::Extraction {
            features: &self.features,
            sift: &self.sift,
        }
    }

    /// How descriptors are matched: `[matching]`'s ratio test and COLMAP's distance limit for
    /// SIFT, `features.xfeat_max_ratio` and `features.xfeat_min_similarity` for XFeat (unit
    /// descriptors: distance = sqrt(2 - 2 cos)).
    pub fn match_options(&self) -> crate::features::matching::MatchOptions {
        let defaults = crate::features::matching::MatchOptions::default();
        let (max_ratio, max_distance) = match self.features.extractor {
            Extractor::Sift => (self.matching.max_ratio, defaults.max_distance),
            Extractor::Xfeat => (
                self.features.xfeat_max_ratio,
                (2.0 - 2.0 * self.features.xfeat_min_similarity).sqrt() as f32,
            ),
        };
        crate::features::matching::MatchOptions {
            max_ratio: max_ratio as f32,
            mutual: self.matching.mutual,
            max_distance,
        }
    }

    /// The matching options a stage record hashes (see [`MatchingKey`]).
    pub fn matching_key(&self) -> MatchingKey<'_> {
        match self.features.extractor {
            Extractor::Sift => MatchingKey::Sift(&self.matching),
            Extractor::Xfeat => MatchingKey::Xfeat(&self.matching, self.match_options()),
        }
    }

    /// The feature options a stage record hashes (see [`FeaturesKey`]).
    pub fn features_key(&self) -> FeaturesKey<'_> {
        match self.features.extractor {
            Extractor::Sift => FeaturesKey::Sift(&self.sift),
            Extractor::Xfeat => FeaturesKey::Xfeat(&self.features),
        }
    }

    /// The inlier rule of a localized frame, for the localization and for the baseline rows
    /// of Table I alike: `localization.min_num_inliers`, or `mapping.abs_pose_min_num_inliers`.
    pub fn localization_min_inliers(&self) -> u32 {
        self.localization
            .min_num_inliers
            .unwrap_or(self.mapping.abs_pose_min_num_inliers)
    }

    /// The config as one video sees it: `[sift]` with the queries' first octave (when it is
    /// a number; `"auto"` is decided against the reference by `pipeline::localize`) and that
    /// query's own overrides (the reference: the config itself).
    pub fn for_video(&self, id: &str) -> std::borrow::Cow<'_, PhantomConfig> {
        let Some(q) = self.query.iter().find(|q| q.id == id) else {
            return std::borrow::Cow::Borrowed(self);
        };
        let mut c = self.clone();
        if let QueryFirstOctave::Fixed(o) = c.sift.query_first_octave {
            c.sift.first_octave = o;
        }
        if let Some(o) = &q.sift {
            c.sift = o.apply(&c.sift);
        }
        std::borrow::Cow::Owned(c)
    }

    /// The `[query.sift]` overrides of query `id`, if it has any.
    pub fn query_sift(&self, id: &str) -> Option<&QuerySift> {
        self.query
            .iter()
            .find(|q| q.id == id)
            .and_then(|q| q.sift.as_ref())
    }

    /// The config for a structure from motion of one video on its own (the plain-SfM
    /// baseline): built like the reference (`[sift]` as it is), with that query's overrides.
    pub fn for_sfm(&self, id: &str) -> std::borrow::Cow<'_, PhantomConfig> {
        match self.query_sift(id) {
            Some(o) => {
                let mut c = self.clone();
                c.sift = o.apply(&self.sift);
                std::borrow::Cow::Owned(c)
            }
            None => std::borrow::Cow::Borrowed(self),
        }
    }

    pub fn video_source(&self, id: &str) -> Result<VideoSource> {
        if id == REFERENCE_ID {
            return Ok(self.reference.clone());
        }
        self.query
            .iter()
            .find(|q| q.id == id)
            .map(|q| q.source())
            .ok_or_else(|| {
                Error::input(
                    &self.source,
                    format!(
                        "no video with id \"{id}\"; expected one of: {}",
                        self.video_ids().join(", ")
                    ),
                )
            })
    }
}

/// Keys an earlier version read, with what replaced them (said when one is found).
const REPLACED_KEYS: [(&str, &str); 1] = [(
    "calyx_reach",
    "`anatomy.calyx_reach` (a ball around the cup's centre) was replaced by \
     `anatomy.calyx_entry`: the fraction of a calyx's branch from its fork past which the scope \
     is inside (default 0.55; README, \"Calyces reached and missed\")",
)];

/// The study's own groups (`study::GROUPS`): a group is compared by its exact name, so
/// spellings of these are made these, and near misses refused.
const KNOWN_GROUPS: [&str; 3] = ["expert", "high_pgy", "low_pgy"];

/// `Low_PGY` and `low-pgy` are `low_pgy`; `lowpgy` or `hihg_pgy` is refused with the group it
/// looks like, since it would otherwise split a study into a fourth group. Any other name is
/// a group of its own (a lab may have `novice`, `attending`).
fn normalise_group(group: &str) -> std::result::Result<String, String> {
    let norm = group.to_ascii_lowercase().replace('-', "_");
    if KNOWN_GROUPS.contains(&norm.as_str()) {
        return Ok(norm);
    }
    let squash = |s: &str| s.replace('_', "");
    for known in KNOWN_GROUPS {
        if squash(&norm) == squash(known) || edit_distance(&norm, known) <= 2 {
            return Err(format!(
                "\"{group}\" looks like the group \"{known}\"; write \"{known}\" (or a name that is clearly a group of its own)"
            ));
        }
    }
    Ok(group.to_string())
}

/// Levenshtein distance (for typo suggestions).
fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut prev = row[0];
        row[0] = i + 1;
        for j in 0..b.len() {
            let cur = row[j + 1];
            row[j + 1] = (prev + usize::from(ca != b[j]))
                .min(row[j] + 1)
                .min(cur + 1);
            prev = cur;
        }
    }
    row[b.len()]
}

/// `~` and `~/…` are the user's home folder, as in a shell (TOML does not expand them).
fn expand_home(p: &Path, home: Option<&Path>) -> PathBuf {
    match (p.strip_prefix("~"), home) {
        (Ok(rest), Some(home)) => home.join(rest),
        _ => p.to_path_buf(),
    }
}

/// serde's type names as a person reads them: "expected u32" is "expected a whole number ≥ 0".
fn plain_types(message: &str) -> String {
    const PLAIN: [(&str, &str); 9] = [
        ("u8", "a whole number ≥ 0"),
        ("u16", "a whole number ≥ 0"),
        ("u32", "a whole number ≥ 0"),
        ("u64", "a whole number ≥ 0"),
        ("usize", "a whole number ≥ 0"),
        ("i32", "a whole number"),
        ("i64", "a whole number"),
        ("f32", "a number"),
        ("f64", "a number"),
    ];
    let mut out = String::new();
    let mut rest = message;
    while let Some(at) = rest.find("expected ") {
        let after = &rest[at + "expected ".len()..];
        let word_len = after
            .find(|c: char| !c.is_ascii_alphanumeric())
            .unwrap_or(after.len());
        out.push_str(&rest[..at + "expected ".len()]);
        match PLAIN.iter().find(|(ty, _)| *ty == &after[..word_len]) {
            Some((_, plain)) => out.push_str(plain),
            None => out.push_str(&after[..word_len]),
        }
        rest = &after[word_len..];
    }
    out.push_str(rest);
    out
}

/// Ids become folder and COLMAP image names: no spaces, no slashes.
fn check_id(id: &str) -> std::result::Result<(), String> {
    if id.is_empty()
        || !id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
    {
        return Err(format!(
            "expected letters, digits, '_' or '-' only, found \"{id}\""
        ));
    }
    Ok(())
}

/// A bad option: its key as written in the config (`matching.max_ratio`) and what was
/// expected; [`PhantomConfig`] adds the file.
type Invalid = (String, String);

fn invalid(key: impl Into<String>, message: impl Into<String>) -> Invalid {
    (key.into(), message.into())
}

/// Every `(key, value)` a finite number > 0.
fn all_positive(values: &[(&str, f64)]) -> std::result::Result<(), Invalid> {
    match values.iter().find(|(_, v)| !(v.is_finite() && *v > 0.0)) {
        Some((key, value)) => Err(invalid(
            *key,
            format!("expected a number > 0, found {value}"),
        )),
        None => Ok(()),
    }
}

impl VideoOptions {
    /// Its values, checked: the first bad one as (key, what was expected).
    fn check(&self, width: u32, height: u32) -> std::result::Result<(), Invalid> {
        if !(self.fps.is_finite() && self.fps > 0.0) {
            return Err(invalid(
                "video.fps",
                format!("expected a frame rate > 0, found {}", self.fps),
            ));
        }
        if self.max_side == Some(0) {
            return Err(invalid("video.max_side", "expected a size > 0 pixels"));
        }
        if let Some([x, y, w, h]) = self.crop {
            if w == 0 || h == 0 || x + w > width || y + h > height {
                return Err(invalid(
                    "video.crop",
                    format!(
                        "expected [x, y, width, height] inside the {}x{} camera image, found [{x}, {y}, {w}, {h}]",
                        width, height
                    ),
                ));
            }
        }
        Ok(())
    }
}

impl SiftOptions {
    /// Its values, checked: the first bad one as (key, what was expected).
    fn check(&self) -> std::result::Result<(), Invalid> {
        if self.peak_threshold.is_nan() || self.peak_threshold <= 0.0 {
            return Err(invalid(
                "sift.peak_threshold",
                "expected a number > 0 (RAUL default 0.002)",
            ));
        }
        if self.max_num_features == 0 {
            return Err(invalid("sift.max_num_features", "expected a count > 0"));
        }
        Ok(())
    }
}

impl MatchingOptions {
    /// Its values, checked: the first bad one as (key, what was expected).
    fn check(&self) -> std::result::Result<(), Invalid> {
        if !(self.max_ratio > 0.0 && self.max_ratio <= 1.0) {
            return Err(invalid(
                "matching.max_ratio",
                format!("expected a ratio in (0, 1], found {}", self.max_ratio),
            ));
        }
        if !(self.min_inlier_ratio >= 0.0 && self.min_inlier_ratio <= 1.0) {
            return Err(invalid(
                "matching.min_inlier_ratio",
                "expected a ratio in [0, 1]",
            ));
        }
        if self.min_num_inliers < 8 || self.min_num_inliers > self.min_num_matches {
            return Err(invalid(
                "matching.min_num_inliers",
                format!(
                    "expected 8 to matching.min_num_matches ({}) verified matches, found {}",
                    self.min_num_matches, self.min_num_inliers
                ),
            ));
        }
        if self.verification_jobs == 0 || self.verification_jobs > 64 {
            return Err(invalid(
                "matching.verification_jobs",
                format!(
                    "expected 1 to 64 processes, found {}",
                    self.verification_jobs
                ),
            ));
        }
        Ok(())
    }
}

impl RetrievalOptions {
    /// Its values, checked: the first bad one as (key, what was expected).
    fn check(&self) -> std::result::Result<(), Invalid> {
        if self.top_k == 0 {
            return Err(invalid(
                "retrieval.top_k",
                "expected at least 1 reference frame per query frame",
            ));
        }
        Ok(())
    }
}

impl MappingOptions {
    /// Its values, checked: the first bad one as (key, what was expected).
    fn check(&self) -> std::result::Result<(), Invalid> {
        if !(self.init_min_tri_angle_deg.is_finite() && self.init_min_tri_angle_deg > 0.0) {
            return Err(invalid(
                "mapping.init_min_tri_angle_deg",
                "expected an angle > 0 (degrees)",
            ));
        }
        if self.ba_local_num_images < 2 {
            return Err(invalid(
                "mapping.ba_local_num_images",
                "expected at least 2 images",
            ));
        }
        if self.ba_local_max_refinements < 1 {
            return Err(invalid(
                "mapping.ba_local_max_refinements",
                "expected at least 1 (adjustments after each registered image)",
            ));
        }
        if !(self.ba_global_ratio.is_finite() && self.ba_global_ratio > 1.0) {
            return Err(invalid(
                "mapping.ba_global_ratio",
                "expected a ratio > 1 (e.g. 1.05)",
            ));
        }
        if self.abs_pose_min_num_inliers < 4 {
            return Err(invalid(
                "mapping.abs_pose_min_num_inliers",
                "expected at least 4 inliers",
            ));
        }
        Ok(())
    }
}

impl LocalizationOptions {
    /// Its values, checked: the first bad one as (key, what was expected).
    fn check(&self) -> std::result::Result<(), Invalid> {
        for (i, a) in self.rotation_angles_deg.iter().enumerate() {
            if ![90, 180, 270].contains(a) {
                return Err(invalid(
                    format!("localization.rotation_angles_deg[{i}]"),
                    format!("expected 90, 180 or 270, found {a}"),
                ));
            }
        }
        if self.max_rounds == 0 {
            return Err(invalid(
                "localization.max_rounds",
                "expected at least 1 round",
            ));
        }
        if let Some(n) = self.min_num_inliers {
            if n < 4 {
                return Err(invalid(
                    "localization.min_num_inliers",
                    format!("expected at least 4 inliers (an absolute pose needs 3 and a check), found {n}"),
                ));
            }
        }
        let e = self.max_reprojection_error_px;
        if !(e.is_finite() && e > 0.0) {
            return Err(invalid(
                "localization.max_reprojection_error_px",
                format!("expected a positive number of pixels, found {e}"),
            ));
        }
        Ok(())
    }
}

impl MetricsOptions {
    /// Its values, checked: the first bad one as (key, what was expected).
    fn check(&self) -> std::result::Result<(), Invalid> {
        all_positive(&[
            ("metrics.resample_hz", self.resample_hz),
            ("metrics.max_gap_s", self.max_gap_s),
            ("metrics.max_speed_mm_s", self.max_speed_mm_s),
        ])?;
        if let Some(f) = self.lowpass_hz {
            if !(f > 0.0 && f < self.resample_hz / 2.0) {
                return Err(invalid(
                    "metrics.lowpass_hz",
                    format!(
                        "expected a cut-off between 0 and half of resample_hz ({}), found {f}",
                        self.resample_hz / 2.0
                    ),
                ));
            }
        }
        if !matches!(self.lowpass_order, 2 | 4 | 6 | 8) {
            return Err(invalid(
                "metrics.lowpass_order",
                format!("expected 2, 4, 6 or 8, found {}", self.lowpass_order),
            ));
        }
        Ok(())
    }
}

impl crate::anatomy::AnatomyOptions {
    /// Its values, checked: the first bad one as (key, what was expected).
    fn check(&self) -> std::result::Result<(), Invalid> {
        all_positive(&[
            ("anatomy.max_speed_mm_s", self.max_speed_mm_s),
            ("anatomy.wall_threshold_mm", self.wall_threshold_mm),
            (
                "anatomy.inspect_max_distance_mm",
                self.inspect_max_distance_mm,
            ),
        ])?;
        if !(self.calyx_entry >= 0.0 && self.calyx_entry < 1.0) {
            return Err(invalid(
                "anatomy.calyx_entry",
                format!(
                    "expected a fraction of the branch in [0, 1), found {}",
                    self.calyx_entry
                ),
            ));
        }
        if !(self.merge_s.is_finite() && self.merge_s >= 0.0) {
            return Err(invalid(
                "anatomy.merge_s",
                format!("expected seconds >= 0, found {}", self.merge_s),
            ));
        }
        if !(self.inspect_angle_deg > 0.0 && self.inspect_angle_deg <= 180.0) {
            return Err(invalid(
                "anatomy.inspect_angle_deg",
                format!(
                    "expected degrees in (0, 180], found {}",
                    self.inspect_angle_deg
                ),
            ));
        }
        if !(self.inspect_max_incidence_deg > 0.0 && self.inspect_max_incidence_deg <= 90.0) {
            return Err(invalid(
                "anatomy.inspect_max_incidence_deg",
                format!(
                    "expected degrees in (0, 90], found {}",
                    self.inspect_max_incidence_deg
                ),
            ));
        }
        if !(self.inspect_every_s.is_finite() && self.inspect_every_s >= 0.0) {
            return Err(invalid(
                "anatomy.inspect_every_s",
                format!("expected seconds >= 0, found {}", self.inspect_every_s),
            ));
        }
        if !self.tip_offset_mm.is_finite() {
            return Err(invalid(
                "anatomy.tip_offset_mm",
                format!("expected a number of mm, found {}", self.tip_offset_mm),
            ));
        }
        Ok(())
    }
}

impl EvaluationOptions {
    /// Its values, checked: the first bad one as (key, what was expected).
    fn check(&self) -> std::result::Result<(), Invalid> {
        all_positive(&[
            ("evaluation.em_rate_hz", self.em_rate_hz),
            ("evaluation.max_time_diff_s", self.max_time_diff_s),
            ("evaluation.offset_search_s", self.offset_search_s),
        ])?;
        Ok(())
    }
}

impl crate::anatomy::CenterlineOptions {
    /// Its values, checked: the first bad one as (key, what was expected).
    fn check(&self) -> std::result::Result<(), Invalid> {
        if let Some(step) = self.step_mm {
            if !(step.is_finite() && step > 0.0) {
                return Err(invalid(
                    "centerline.step_mm",
                    format!("expected mm > 0, found {step}"),
                ));
            }
        }
        if !(self.min_branch_radii.is_finite() && self.min_branch_radii >= 0.0) {
            return Err(invalid(
                "centerline.min_branch_radii",
                "expected a number >= 0",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Dir(tempfile::TempDir);

    fn setup() -> Dir {
        let d = tempfile::tempdir().unwrap();
        std::fs::write(d.path().join("ref.mp4"), b"x").unwrap();
        std::fs::write(d.path().join("q1.mp4"), b"x").unwrap();
        Dir(d)
    }

    const MINIMAL: &str = r#"
[phantom]
name = "kidney-a"

[camera]
model = "PINHOLE"
params = [200.0, 200.0, 160.0, 160.0]
width = 320
height = 320

[reference]
video = "ref.mp4"

[[query]]
id = "p01"
video = "q1.mp4"
participant = "P01"
group = "expert"
"#;

    fn parse(d: &Dir, text: &str) -> Result<PhantomConfig> {
        PhantomConfig::from_toml(text, &d.0.path().join("phantom.toml"))
    }

    fn message(r: Result<PhantomConfig>) -> String {
        match r {
            Ok(_) => panic!("expected an error"),
            Err(e) => {
                assert_eq!(e.exit_code(), 2, "{e}");
                e.to_string()
            }
        }
    }

    #[test]
    fn bad_anatomy_options_name_the_field() {
        let d = setup();
        for (section, key) in [
            ("calyx_entry = 1.0", "anatomy.calyx_entry"),
            ("calyx_entry = nan", "anatomy.calyx_entry"),
            ("max_speed_mm_s = -1.0", "anatomy.max_speed_mm_s"),
            ("wall_threshold_mm = nan", "anatomy.wall_threshold_mm"),
            ("merge_s = -0.1", "anatomy.merge_s"),
            ("inspect_angle_deg = 200.0", "anatomy.inspect_angle_deg"),
            ("tip_offset_mm = inf", "anatomy.tip_offset_mm"),
        ] {
            let m = message(parse(&d, &format!("{MINIMAL}\n[anatomy]\n{section}\n")));
            assert!(
                m.contains(key) && m.contains("phantom.toml"),
                "{section}: {m}"
            );
        }
        let c = parse(
            &d,
            &format!("{MINIMAL}\n[anatomy]\nwall_threshold_mm = 0.5\n"),
        )
        .unwrap();
        assert_eq!(c.anatomy.wall_threshold_mm, 0.5);
        assert_eq!(c.anatomy.calyx_entry, 0.55);
        let m = message(parse(&d, &format!("{MINIMAL}\n[anatomy]\nneck = 1\n")));
        assert!(m.contains("neck"), "{m}");
        // A key of an earlier version: refused, saying what replaced it.
        let m = message(parse(
            &d,
            &format!("{MINIMAL}\n[anatomy]\ncalyx_reach = 0.5\n"),
        ));
        assert!(
            m.contains("unknown field `calyx_reach`") && m.contains("anatomy.calyx_entry"),
            "{m}"
        );
    }

    #[test]
    fn bad_mapping_options_name_the_field() {
        let d = setup();
        for (line, key) in [
            (
                "ba_local_max_refinements = 0",
                "mapping.ba_local_max_refinements",
            ),
            ("ba_local_num_images = 1", "mapping.ba_local_num_images"),
            ("ba_global_ratio = 1.0", "mapping.ba_global_ratio"),
            (
                "init_min_tri_angle_deg = 0.0",
                "mapping.init_min_tri_angle_deg",
            ),
        ] {
            let m = message(parse(&d, &format!("{MINIMAL}\n[mapping]\n{line}\n")));
            assert!(m.contains(key) && m.contains("phantom.toml"), "{line}: {m}");
        }
        let c = parse(
            &d,
            &format!("{MINIMAL}\n[mapping]\nba_local_max_refinements = 2\n"),
        )
        .unwrap();
        assert_eq!(c.mapping.ba_local_max_refinements, 2);
        assert_eq!(
            parse(&d, MINIMAL).unwrap().mapping.ba_local_max_refinements,
            1
        );
    }

    #[test]
    fn sift_stage_keys_are_as_before_features_and_xfeat_keys_carry_its_matching() {
        let d = setup();
        let sift = parse(&d, MINIMAL).unwrap();
        assert_eq!(
            json(&sift.matching_key()),
            serde_json::to_value(&sift.matching).unwrap()
        );
        assert_eq!(
            json(&sift.features_key()),
            serde_json::to_value(&sift.sift).unwrap()
        );
        let xfeat = parse(
            &d,
            &format!("{MINIMAL}\n[features]\nextractor = \"xfeat\"\nxfeat_min_similarity = 0.9\n"),
        );
        if !crate::features::xfeat::BUILT {
            let m = message(xfeat);
            assert!(
                m.contains("features.extractor") && m.contains("--features xfeat"),
                "{m}"
            );
            return;
        }
        let xfeat = xfeat.unwrap();
        let o = xfeat.match_options();
        assert_eq!(o.max_ratio, 0.9);
        assert!((o.max_distance - 0.2f32.sqrt()).abs() < 1e-6, "{o:?}");
        assert_ne!(
            json(&xfeat.matching_key()),
            serde_json::to_value(&xfeat.matching).unwrap()
        );
        let m = message(parse(
            &d,
            &format!("{MINIMAL}\n[features]\nxfeat_min_similarity = 1.5\n"),
        ));
        assert!(m.contains("features.xfeat_min_similarity"), "{m}");
    }

    #[test]
    fn xfeat_in_a_build_without_it_is_refused_with_the_build_command() {
        assert!(extractor_built(Extractor::Sift, false).is_ok());
        assert!(extractor_built(Extractor::Xfeat, true).is_ok());
        let (key, m) = extractor_built(Extractor::Xfeat, false).unwrap_err();
        assert_eq!(key, "features.extractor");
        assert!(m.contains("cargo build --release --features xfeat"), "{m}");
    }

    fn json<T: serde::Serialize>(v: &T) -> serde_json::Value {
        serde_json::to_value(v).unwrap()
    }

    #[test]
    fn minimal_config_resolves_paths_and_defaults() {
        let d = setup();
        let c = parse(&d, MINIMAL).unwrap();
        assert_eq!(c.reference.video, d.0.path().join("ref.mp4"));
        assert_eq!(c.query[0].video, d.0.path().join("q1.mp4"));
        assert_eq!(c.phantom.workspace, d.0.path().join("workspace"));
        assert_eq!(c.sift.peak_threshold, 0.002);
        assert_eq!(c.video.fps, 10.0);
        assert_eq!(c.camera.fov.mode, FovMode::Auto);
        assert_eq!(c.video_ids(), vec!["reference", "p01"]);
    }

    #[test]
    fn unknown_key_names_its_path() {
        let d = setup();
        let text = MINIMAL.replace("group = \"expert\"", "group = \"expert\"\ncolour = 3");
        let m = message(parse(&d, &text));
        assert!(m.contains("phantom.toml"), "{m}");
        assert!(m.contains("query[0]"), "{m}");
        assert!(m.contains("unknown field `colour`"), "{m}");
    }

    #[test]
    fn wrong_type_names_key_and_line() {
        let d = setup();
        let text = MINIMAL.replace("width = 320", "width = \"wide\"");
        let m = message(parse(&d, &text));
        assert!(m.contains("camera.width"), "{m}");
        assert!(m.contains("invalid type"), "{m}");
        assert!(m.contains("line 8"), "{m}");
    }

    #[test]
    fn missing_file_names_key_and_path() {
        let d = setup();
        let text = MINIMAL.replace("q1.mp4", "missing.mp4");
        let m = message(parse(&d, &text));
        assert!(m.contains("query[0].video"), "{m}");
        assert!(m.contains("missing.mp4 does not exist"), "{m}");
    }

    #[test]
    fn wrong_param_count_lists_expected_params() {
        let d = setup();
        let text = MINIMAL.replace("model = \"PINHOLE\"", "model = \"OPENCV\"");
        let m = message(parse(&d, &text));
        assert!(m.contains("camera.params"), "{m}");
        assert!(m.contains("OPENCV takes 8 parameters"), "{m}");
    }

    #[test]
    fn duplicate_and_bad_ids_are_rejected() {
        let d = setup();
        let text = format!("{MINIMAL}\n[[query]]\nid = \"p01\"\nvideo = \"q1.mp4\"\nparticipant = \"P02\"\ngroup = \"low_pgy\"\n");
        assert!(message(parse(&d, &text)).contains("query[1].id"));
        let text = MINIMAL.replace("id = \"p01\"", "id = \"p 01\"");
        assert!(message(parse(&d, &text)).contains("query[0].id"));
    }

    #[test]
    fn circle_mask_needs_center_and_radius() {
        let d = setup();
        let text = MINIMAL.replace(
            "height = 320",
            "height = 320\nfov = { mode = \"circle\", radius = 150.0 }",
        );
        assert!(message(parse(&d, &text)).contains("camera.fov.center"));
    }

    #[test]
    fn ids_equal_up_to_case_clash() {
        let d = setup();
        let text = format!("{MINIMAL}\n[[query]]\nid = \"P01\"\nvideo = \"q1.mp4\"\nparticipant = \"P02\"\ngroup = \"low_pgy\"\n");
        let m = message(parse(&d, &text));
        assert!(m.contains("query[1].id") && m.contains("\"p01\""), "{m}");
        let text = MINIMAL.replace("id = \"p01\"", "id = \"Reference\"");
        assert!(message(parse(&d, &text)).contains("reference video's id"));
    }

    #[test]
    fn group_spellings_are_normalised_and_near_misses_refused() {
        let d = setup();
        for (given, expected) in [
            ("Low_PGY", "low_pgy"),
            ("high-pgy", "high_pgy"),
            ("EXPERT", "expert"),
            ("novice", "novice"),
        ] {
            let text = MINIMAL.replace("group = \"expert\"", &format!("group = \"{given}\""));
            assert_eq!(
                parse(&d, &text).unwrap().query[0].group,
                expected,
                "{given}"
            );
        }
        for (given, suggested) in [
            ("lowpgy", "low_pgy"),
            ("hihg_pgy", "high_pgy"),
            ("expret", "expert"),
            ("low_pg", "low_pgy"),
        ] {
            let text = MINIMAL.replace("group = \"expert\"", &format!("group = \"{given}\""));
            let m = message(parse(&d, &text));
            assert!(
                m.contains("query[0].group") && m.contains(&format!("write \"{suggested}\"")),
                "{given}: {m}"
            );
        }
    }

    #[test]
    fn home_folder_is_expanded() {
        let home = Path::new("/home/tech");
        assert_eq!(
            expand_home(Path::new("~/runs/a"), Some(home)),
            home.join("runs/a")
        );
        assert_eq!(expand_home(Path::new("~"), Some(home)), home.to_path_buf());
        assert_eq!(
            expand_home(Path::new("a/~/b"), Some(home)),
            Path::new("a/~/b")
        );
        assert_eq!(
            expand_home(Path::new("~x/b"), Some(home)),
            Path::new("~x/b")
        );
        let d = setup();
        let text = MINIMAL.replace(
            "name = \"kidney-a\"",
            "name = \"kidney-a\"\nworkspace = \"~/ws\"",
        );
        let c = parse(&d, &text).unwrap();
        assert!(
            !c.phantom.workspace.to_string_lossy().contains('~'),
            "{}",
            c.phantom.workspace.display()
        );
    }

    #[test]
    fn type_errors_read_plainly() {
        let d = setup();
        let text = MINIMAL.replace("width = 320", "width = -3");
        let m = message(parse(&d, &text));
        assert!(
            m.contains("camera.width") && m.contains("expected a whole number ≥ 0"),
            "{m}"
        );
        assert!(!m.contains("u32"), "{m}");
        assert_eq!(
            plain_types("invalid type: string, expected f64"),
            "invalid type: string, expected a number"
        );
        assert_eq!(
            plain_types("expected u32s, expected a map"),
            "expected u32s, expected a map"
        );
    }

    #[test]
    fn fov_circle_must_lie_on_the_image_and_mask_something() {
        let d = setup();
        let with = |fov: &str| {
            MINIMAL.replace(
                "height = 320",
                &format!("height = 320\nfov = {{ mode = \"circle\", {fov} }}"),
            )
        };
        // Flattened at top and bottom: the circle leaves the image, which is fine.
        parse(&d, &with("center = [160.0, 160.0], radius = 190.0")).unwrap();
        let m = message(parse(&d, &with("center = [160.0, 160.0], radius = 400.0")));
        assert!(
            m.contains("camera.fov.radius") && m.contains("masks nothing"),
            "{m}"
        );
        let m = message(parse(&d, &with("center = [480.0, 160.0], radius = 100.0")));
        assert!(
            m.contains("camera.fov.center") && m.contains("outside"),
            "{m}"
        );
    }

    #[test]
    fn a_query_may_change_detection_but_not_descriptors() {
        let d = setup();
        let text =
            format!("{MINIMAL}[query.sift]\npeak_threshold = 0.001\nmax_num_features = 4000\n");
        let c = parse(&d, &text).unwrap();
        let q = c.for_video("p01");
        assert_eq!(q.sift.peak_threshold, 0.001);
        assert_eq!(q.sift.max_num_features, 4000);
        assert_eq!(q.sift.num_octaves, c.sift.num_octaves);
        assert_eq!(c.sift.query_first_octave, QueryFirstOctave::Auto);
        assert_eq!(
            q.sift.first_octave, -1,
            "auto is decided by the localization"
        );
        assert_eq!(
            c.for_sfm("p01").sift.first_octave,
            -1,
            "plain SfM as the reference"
        );
        assert_eq!(c.for_sfm("p01").sift.peak_threshold, 0.001);
        let text =
            format!("{MINIMAL}[sift]\nquery_first_octave = 0\n[query.sift]\nfirst_octave = 1\n");
        let c2 = parse(&d, &text).unwrap();
        assert_eq!(
            c2.for_video("p01").sift.first_octave,
            1,
            "the query's own wins"
        );
        let text = format!("{MINIMAL}[sift]\nquery_first_octave = 0\n");
        let c3 = parse(&d, &text).unwrap();
        assert_eq!(c3.for_video("p01").sift.first_octave, 0);
        assert_eq!(c3.for_video("reference").sift.first_octave, -1);
        let m = message(parse(
            &d,
            &format!("{MINIMAL}[sift]\nquery_first_octave = \"fast\"\n"),
        ));
        assert!(
            m.contains("sift.query_first_octave") && m.contains("auto"),
            "{m}"
        );
        assert_eq!(
            c.for_video("reference").sift,
            c.sift,
            "the reference keeps [sift]"
        );
        let text = format!("{MINIMAL}[query.sift]\nupright = true\n");
        let m = message(parse(&d, &text));
        assert!(
            m.contains("query[0].sift") && m.contains("unknown field `upright`"),
            "{m}"
        );
        let text = format!("{MINIMAL}[query.sift]\npeak_threshold = -1.0\n");
        assert!(message(parse(&d, &text)).contains("query[0].sift.peak_threshold"));
    }

    #[test]
    fn example_config_parses() {
        // The shipped example must stay valid: its files are resolved against a temp dir.
        let d = tempfile::tempdir().unwrap();
        let text = include_str!("../configs/example-phantom.toml");
        let c = PhantomConfig::from_toml(text, &d.path().join("example.toml"));
        // Its videos do not exist here, so the first missing file is the error.
        let m = message(c);
        assert!(m.contains("reference.video"), "{m}");
    }
}
