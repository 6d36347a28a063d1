//! Fuzzing on stable Rust: every reader of outside data gets mutated inputs (byte flips,
//! truncations, insertions, repeated and spliced chunks, interesting numbers) grown from the
//! committed seed corpus (`tests/fixtures/fuzz/`, `tests/fixtures/em/`, the example config, a
//! COLMAP model written by RAUL), and must answer with a value or an error, never a panic.
//! `cargo fuzz` needs a nightly toolchain, which the registries here do not offer; this is a
//! seeded mutational fuzzer instead (ChaCha, so a failure reproduces from its seed and case).
//!
//! Each target runs `RAUL_FUZZ_CASES` cases (default 20000) or `RAUL_FUZZ_SECONDS` seconds
//! (default 20), whichever ends first, and prints the executions reached. A panicking input is
//! written to `target/tmp/fuzz-crashes/` and the test fails naming it.

mod common;

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use raul::colmap::camera::{Camera, CameraModel};
use raul::colmap::model::{Image, Point2D, Point3D, Reconstruction};
use raul::config::{AnatomicalFrame, PhantomConfig};

const INTERESTING: [&[u8]; 12] = [
    b"0",
    b"-1",
    b"4294967296",
    b"18446744073709551615",
    b"1e308",
    b"NaN",
    b"inf",
    b"-3.697314E28",
    b"\"",
    b",",
    b"\n",
    b"\xff\xff\xff\xff",
];

/// One mutation of `seed` (sometimes several stacked).
fn mutate(rng: &mut ChaCha8Rng, seed: &[u8], corpus: &[Vec<u8>]) -> Vec<u8> {
    let mut v = seed.to_vec();
    for _ in 0..rng.gen_range(1..=4) {
        let n = v.len();
        match rng.gen_range(0..8) {
            0 if n > 0 => {
                let i = rng.gen_range(0..n);
                v[i] ^= 1 << rng.gen_range(0..8);
            }
            1 if n > 0 => {
                let i = rng.gen_range(0..n);
                v[i] = rng.gen();
            }
            2 => v.truncate(rng.gen_range(0..=n)),
            3 => {
                let i = rng.gen_range(0..=n);
                let x = INTERESTING[rng.gen_range(0..INTERESTING.len())];
                v.splice(i..i, x.iter().copied());
            }
            4 if n > 1 => {
                // Repeat a chunk.
                let a = rng.gen_range(0..n);
                let b = (a + rng.gen_range(1..64)).min(n);
                let chunk = v[a..b].to_vec();
                let at = rng.gen_range(0..=v.len());
                v.splice(at..at, chunk);
            }
            5 if n > 1 => {
                // Delete a chunk.
                let a = rng.gen_range(0..n);
                let b = (a + rng.gen_range(1..64)).min(n);
                v.drain(a..b);
            }
            6 => {
                // Splice another corpus entry in.
                let other = &corpus[rng.gen_range(0..corpus.len())];
                if !other.is_empty() {
                    let a = rng.gen_range(0..other.len());
                    let b = (a + rng.gen_range(1..256)).min(other.len());
                    let at = rng.gen_range(0..=v.len());
                    v.splice(at..at, other[a..b].iter().copied());
                }
            }
            _ if n >= 4 => {
                // Overwrite 4 bytes with an extreme little-endian integer (binary formats).
                let i = rng.gen_range(0..n - 3);
                let x: u32 = [0, 1, u32::MAX, i32::MAX as u32, 0x8000_0000][rng.gen_range(0..5)];
                v[i..i + 4].copy_from_slice(&x.to_le_bytes());
            }
            _ => {}
        }
    }
    v
}

fn budget() -> (usize, Duration) {
    let cases = std::env::var("RAUL_FUZZ_CASES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(20000);
    let secs = std::env::var("RAUL_FUZZ_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(20.0);
    (cases, Duration::from_secs_f64(secs))
}

/// Run `target` on mutations of the `seeds` (the seeds themselves first). `target` gets the
/// bytes and returns whether the input was accepted (for the count of accepted inputs).
fn fuzz(name: &str, seeds: &[Vec<u8>], target: &dyn Fn(&[u8]) -> bool) {
    assert!(!seeds.is_empty());
    let (cases, time) = budget();
    let mut rng = ChaCha8Rng::seed_from_u64(0x5241_554c);
    let started = Instant::now();
    let (mut runs, mut accepted) = (0usize, 0usize);
    // Quiet panics: a caught one is reported below with its input.
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let mut crash: Option<(usize, Vec<u8>, String)> = None;
    while runs < cases && started.elapsed() < time {
        let input = if runs < seeds.len() {
            seeds[runs].clone()
        } else {
            let s = &seeds[rng.gen_range(0..seeds.len())];
            mutate(&mut rng, s, seeds)
        };
        match catch_unwind(AssertUnwindSafe(|| target(&input))) {
            Ok(ok) => accepted += usize::from(ok),
            Err(p) => {
                let msg = p
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_default();
                crash = Some((runs, input, msg));
                break;
            }
        }
        runs += 1;
    }
    std::panic::set_hook(hook);
    println!(
        "fuzz {name}: {runs} executions in {:.1} s, {accepted} accepted, {} rejected with an error",
        started.elapsed().as_secs_f64(),
        runs - accepted
    );
    if let Some((case, input, msg)) = crash {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("fuzz-crashes");
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join(format!("{name}-case{case}"));
        std::fs::write(&file, &input).unwrap();
        panic!(
            "fuzz {name}: case {case} panicked ({msg}); input in {}",
            file.display()
        );
    }
    assert!(
        accepted > 0,
        "fuzz {name}: not even the seeds were accepted"
    );
}

fn read(p: impl AsRef<Path>) -> Vec<u8> {
    std::fs::read(p.as_ref()).unwrap_or_else(|e| panic!("{}: {e}", p.as_ref().display()))
}

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

/// A file of the given name in a scratch folder, holding `bytes`.
fn as_file(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

#[test]
fn fuzz_config_parser() {
    let example = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/example-phantom.toml");
    let seeds = vec![
        read(&example),
        b"[phantom]\nname = \"a\"\nworkspace = \"w\"\n".to_vec(),
    ];
    // The example names videos that do not exist here: "accepted" counts every answer that
    // is a config or an input error naming the file (exit code 2), as a user would get it.
    fuzz("config", &seeds, &|b| {
        let text = String::from_utf8_lossy(b);
        match PhantomConfig::from_toml(&text, &example) {
            Ok(_) => true,
            Err(e) => e.exit_code() == 2 && e.to_string().contains("example-phantom.toml"),
        }
    });
}

#[test]
fn fuzz_em_exports() {
    let em = fixtures().join("em");
    let seeds = vec![
        read(em.join("ndi_track_two_tools.csv")),
        read(em.join("capi_sample.csv")),
    ];
    fuzz("em", &seeds, &|b| {
        raul::evaluation::em::parse_em_export(&String::from_utf8_lossy(b)).is_ok()
    });
}

#[test]
fn fuzz_mesh_readers() {
    let dir = common::scratch("fuzz_mesh");
    let f = fixtures().join("fuzz");
    for ext in ["stl", "obj", "ply"] {
        let mut seeds = vec![read(f.join(format!("tetra.{ext}")))];
        if ext == "stl" {
            // The binary form too: 80-byte header, count, 50 bytes per triangle.
            let mut b = vec![0u8; 80];
            b.extend(1u32.to_le_bytes());
            for v in [0f32, 0., 1., 0., 0., 0., 1., 0., 0., 0., 1., 0.] {
                b.extend(v.to_le_bytes());
            }
            b.extend([0u8, 0]);
            seeds.push(b);
        }
        fuzz(&format!("mesh.{ext}"), &seeds, &|b| {
            let p = as_file(&dir, &format!("m.{ext}"), b);
            raul::geometry::mesh::TriMesh::read(&p).is_ok()
        });
    }
}

#[test]
fn fuzz_labelmap_readers() {
    let dir = common::scratch("fuzz_labelmap");
    let raw = b"NRRD0004\ntype: uchar\ndimension: 3\nspace: left-posterior-superior\nsizes: 3 2 2\n\
space directions: (0.5,0,0) (0,0.5,0) (0,0,1)\nspace origin: (1,2,3)\nencoding: raw\n\
Segment0_Name:=collecting system\nSegment0_LabelValue:=1\n\n\x00\x01\x01\x00\x01\x00\x00\x01\x01\x00\x01\x00"
        .to_vec();
    let seeds = vec![raw, read(fixtures().join("labelmaps/t-junction.seg.nrrd"))];
    fuzz("labelmap.nrrd", &seeds, &|b| {
        let p = as_file(&dir, "l.nrrd", b);
        raul::geometry::labelmap::Labelmap::read(&p).is_ok()
    });
}

#[test]
fn fuzz_markups() {
    let dir = common::scratch("fuzz_markups");
    let seeds = vec![read(fixtures().join("fuzz/landmarks.mrk.json"))];
    fuzz("mrk.json", &seeds, &|b| {
        let p = as_file(&dir, "l.mrk.json", b);
        raul::slicer::read_markups(&p, AnatomicalFrame::Ras).is_ok()
    });
}

/// A small model with every kind of record, as RAUL writes it.
fn small_model() -> Reconstruction {
    let mut r = Reconstruction::default();
    r.cameras.insert(
        1,
        Camera::new(
            CameraModel::Opencv,
            64,
            48,
            vec![50.0, 50.0, 32.0, 24.0, -0.1, 0.01, 1e-4, -2e-4],
        ),
    );
    for id in [1u32, 2] {
        r.images.insert(
            id,
            Image {
                image_id: id,
                qvec: [1.0, 0.0, 0.0, 0.0],
                tvec: [id as f64, 0.0, 0.0],
                camera_id: 1,
                name: format!("reference/{id:06}.png"),
                points2d: vec![
                    Point2D {
                        xy: [1.5, 2.5],
                        point3d_id: Some(9),
                    },
                    Point2D {
                        xy: [3.0, 4.0],
                        point3d_id: None,
                    },
                ],
            },
        );
    }
    r.points3d.insert(
        9,
        Point3D {
            xyz: [0.0, 0.0, 5.0],
            rgb: [10, 20, 30],
            error: 0.5,
            track: vec![(1, 0), (2, 0)],
        },
    );
    r
}

#[test]
fn fuzz_colmap_model_files() {
    let dir = common::scratch("fuzz_model");
    let good = dir.join("good");
    small_model().write_bin(&good).unwrap();
    for file in ["cameras.bin", "images.bin", "points3D.bin"] {
        let seeds = vec![read(good.join(file))];
        let work = dir.join(file.replace('.', "_"));
        std::fs::create_dir_all(&work).unwrap();
        for other in ["cameras.bin", "images.bin", "points3D.bin"] {
            std::fs::copy(good.join(other), work.join(other)).unwrap();
        }
        fuzz(file, &seeds, &|b| {
            std::fs::write(work.join(file), b).unwrap();
            Reconstruction::read_bin(&work).is_ok()
        });
    }
}

#[test]
fn fuzz_database_blobs() {
    use raul::colmap::database::Keypoints;
    let good: Vec<u8> = (0..24u32)
        .flat_map(|i| (i as f32 * 1.5).to_le_bytes())
        .collect();
    let seeds = vec![good, vec![0u8; 0]];
    fuzz("keypoints blob", &seeds, &|b| {
        // The shape comes from the row's own columns; take it from the first bytes.
        let cols = [2usize, 4, 6, 3][b.first().copied().unwrap_or(0) as usize % 4];
        let rows = if cols == 0 { 0 } else { b.len() / (4 * cols) };
        match Keypoints::from_blob(rows, cols, b) {
            Some(k) => {
                for i in 0..rows {
                    let _ = k.row(i);
                }
                true
            }
            None => false,
        }
    });
}
