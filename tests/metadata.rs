//! The package's metadata says what is true: `rust-version` is the highest that the locked
//! dependencies declare (`cargo +<msrv>` cannot be installed offline, so the lockfile's
//! packages are read from cargo's registry sources, where the build put them), and the
//! licence files `Cargo.toml` names exist.

use std::path::{Path, PathBuf};

fn manifest_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn parse_version(v: &str) -> Vec<u64> {
    v.split('.').map(|p| p.parse().unwrap_or(0)).collect()
}

/// cargo's unpacked registry sources (`$CARGO_HOME/registry/src/*`).
fn registry_src_dirs() -> Vec<PathBuf> {
    let home = std::env::var_os("CARGO_HOME")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| Path::new(&h).join(".cargo")))
        .expect("CARGO_HOME or HOME");
    std::fs::read_dir(home.join("registry/src"))
        .map(|r| r.filter_map(|e| e.ok().map(|e| e.path())).collect())
        .unwrap_or_default()
}

#[test]
fn rust_version_is_what_the_lockfile_needs() {
    let manifest: toml::Table = std::fs::read_to_string(manifest_dir().join("Cargo.toml"))
        .unwrap()
        .parse()
        .unwrap();
    let ours = manifest["package"]["rust-version"]
        .as_str()
        .expect("Cargo.toml has a rust-version")
        .to_string();
    let lock: toml::Table = std::fs::read_to_string(manifest_dir().join("Cargo.lock"))
        .unwrap()
        .parse()
        .unwrap();
    let registries = registry_src_dirs();
    if registries.is_empty() {
        // Sources replaced by a vendored folder: cargo unpacked nothing to read here.
        println!("no cargo registry sources unpacked (vendored build?): nothing to compare");
        return;
    }
    let (mut found, mut registry_packages) = (0, 0);
    let mut highest: Option<(Vec<u64>, String, String)> = None;
    for p in lock["package"].as_array().unwrap() {
        let Some(source) = p.get("source").and_then(|s| s.as_str()) else {
            continue; // this package itself
        };
        if !source.starts_with("registry+") {
            continue;
        }
        registry_packages += 1;
        let (name, version) = (p["name"].as_str().unwrap(), p["version"].as_str().unwrap());
        let Some(toml_path) = registries
            .iter()
            .map(|r| r.join(format!("{name}-{version}/Cargo.toml")))
            .find(|t| t.is_file())
        else {
            continue; // not unpacked here (e.g. a target-specific dependency)
        };
        found += 1;
        let dep: toml::Table = std::fs::read_to_string(&toml_path)
            .unwrap()
            .parse()
            .unwrap();
        let Some(rv) = dep
            .get("package")
            .and_then(|p| p.get("rust-version"))
            .and_then(|v| v.as_str())
        else {
            continue;
        };
        let v = parse_version(rv);
        if highest.as_ref().is_none_or(|(h, _, _)| v > *h) {
            highest = Some((v, rv.to_string(), format!("{name} {version}")));
        }
    }
    println!("{found} of {registry_packages} locked registry packages found in cargo's sources");
    // The build unpacks every dependency it compiles: most must be there.
    assert!(
        found * 2 > registry_packages,
        "only {found} of {registry_packages} locked packages found under {registries:?}"
    );
    let (h, rv, who) = highest.expect("some dependency declares a rust-version");
    println!("highest rust-version among them: {rv} ({who}); Cargo.toml says {ours}");
    let mut o = parse_version(&ours);
    o.resize(h.len().max(o.len()), 0);
    let mut hh = h.clone();
    hh.resize(o.len(), 0);
    assert!(
        o >= hh,
        "Cargo.toml's rust-version {ours} is below {rv}, which {who} needs"
    );
}

#[test]
fn the_licences_cargo_toml_names_exist() {
    let manifest: toml::Table = std::fs::read_to_string(manifest_dir().join("Cargo.toml"))
        .unwrap()
        .parse()
        .unwrap();
    let license = manifest["package"]["license"].as_str().unwrap();
    assert_eq!(license, "MIT OR Apache-2.0");
    for f in ["LICENSE-MIT", "LICENSE-APACHE"] {
        let text = std::fs::read_to_string(manifest_dir().join(f)).unwrap();
        assert!(text.len() > 500, "{f} is too short to be the licence");
    }
    assert!(manifest_dir().join("CHANGELOG.md").is_file());
}
