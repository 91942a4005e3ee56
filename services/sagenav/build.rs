//! Records the git commit the binary was built from, for result provenance.

fn main() {
    // Read when the script runs (as in services/proto/build.rs): a compiled script shared
    // by two checkouts would otherwise ask the other checkout's git.
    let root = std::path::PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets CARGO_MANIFEST_DIR")).join("../..");
    // The index changes on every add and commit; the sources' mtimes say the tree moved.
    for f in [".git/HEAD", ".git/refs/heads", ".git/packed-refs", ".git/index", "services", "proto", "Cargo.toml", "Cargo.lock"] {
        let p = root.join(f);
        if p.exists() {
            println!("cargo:rerun-if-changed={}", p.display());
        }
    }
    let commit = std::process::Command::new("git")
        .args(["rev-parse", "--short=12", "HEAD"])
        .current_dir(&root)
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_else(|| "unknown".to_string());
    // A binary built from uncommitted changes says so: its results are not that commit's.
    let dirty = std::process::Command::new("git")
        .args(["status", "--porcelain", "--untracked-files=no", "--", "services", "proto", "Cargo.toml", "Cargo.lock"])
        .current_dir(&root)
        .output()
        .ok()
        .filter(|o| o.status.success())
        .is_some_and(|o| !o.stdout.is_empty());
    let commit = if dirty && commit != "unknown" { format!("{commit}-dirty") } else { commit };
    println!("cargo:rustc-env=SAGENAV_COMMIT={commit}");
}
