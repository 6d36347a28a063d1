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

use raul::colmap::database::image_ids_from_pair_id;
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

    let conn = rusqlite::Connection::open(&source).unwrap();
    let names: HashMap<u32, String> = conn
        .prepare("SELECT image_id, name FROM images")
        .unwrap()
        .query_map([], |r| Ok((r.get(0)?, r.get(1)?)))
        .unwrap()
        .map(|r| r.unwrap())
        .collect();
    let pair_ids: Vec<i64> = conn
        .prepare("SELECT pair_id FROM matches WHERE rows >= ?1 ORDER BY pair_id")
        .unwrap()
        .query_map([config.matching.min_num_matches as i64], |r| r.get(0))
        .unwrap()
        .map(|r| r.unwrap())
        .take(max_pairs)
        .collect();
    drop(conn);
    let mut list = String::new();
    for &p in &pair_ids {
        let (a, b) = image_ids_from_pair_id(p);
        list += &format!("{} {}\n", names[&a], names[&b]);
    }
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
