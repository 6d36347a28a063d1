//! Compare RAUL's geometric verification with COLMAP's on the raw matches of a database.
//!
//! `cargo run --release --example verify_compare -- CONFIG DATABASE [MAX_PAIRS]`
//!
//! Both verifiers get a copy of DATABASE with every two-view geometry removed and the same
//! pair list (every pair with at least `matching.min_num_matches` raw matches, or the first
//! MAX_PAIRS of them); they run one after the other in this invocation, with CONFIG's
//! `[matching]` settings. Prints the time of each and their ratio, how many pairs each
//! verified, how many both did, and the overlap of their inlier sets.

use std::collections::HashMap;
use std::path::PathBuf;

use raul::colmap::database::Database;
use raul::colmap::runner::Colmap;
use raul::config::PhantomConfig;
use raul::pipeline::reference::compare_verifiers;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 3 {
        eprintln!("usage: verify_compare CONFIG DATABASE [MAX_PAIRS]");
        std::process::exit(2);
    }
    let config = PhantomConfig::load(&PathBuf::from(&args[1])).unwrap_or_else(|e| {
        eprintln!("{e}");
        std::process::exit(2)
    });
    let source = PathBuf::from(&args[2]);
    let max_pairs: usize = args
        .get(3)
        .map(|s| s.parse().unwrap())
        .unwrap_or(usize::MAX);
    let dir = tempfile::tempdir().unwrap();

    let db = Database::open(&source).unwrap();
    let names: HashMap<_, _> = db
        .images()
        .unwrap()
        .into_iter()
        .map(|i| (i.image_id, i.name))
        .collect();
    let pair_ids: Vec<_> = db
        .pairs_with_matches(config.matching.min_num_matches as usize)
        .unwrap()
        .into_iter()
        .take(max_pairs)
        .collect();
    drop(db);
    let list: String = pair_ids
        .iter()
        .map(|(a, b)| format!("{} {}\n", names[a], names[b]))
        .collect();
    let pairs = dir.path().join("pairs.txt");
    std::fs::write(&pairs, list).unwrap();

    let colmap = Colmap::find().unwrap();
    let (colmap_s, raul_s, a) =
        compare_verifiers(&colmap, &source, &pairs, &config, dir.path()).unwrap();
    println!(
        "{} pairs: COLMAP {:.1} s, {} verified, {} inliers; RAUL {:.1} s, {} verified, {} inliers",
        pair_ids.len(),
        colmap_s,
        a.verified_a,
        a.inliers_a,
        raul_s,
        a.verified_b,
        a.inliers_b
    );
    println!(
        "time RAUL/COLMAP {:.3}; verified by both {}, COLMAP only {}, RAUL only {}; \
         inlier Jaccard on common pairs {:.3}",
        raul_s / colmap_s,
        a.verified_both,
        a.verified_a - a.verified_both,
        a.verified_b - a.verified_both,
        a.inlier_jaccard
    );
}
