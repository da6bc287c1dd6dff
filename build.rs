//! Embeds the commit this extension is built from as EHPY_COMMIT (for `ehpy.build_info()`):
//! `EHPY_COMMIT` from the environment if set, else `git rev-parse HEAD` when this crate is the
//! top of a git work tree, else "unknown" (an sdist, or a tree unpacked inside another repo).

use std::path::{Path, PathBuf};
use std::process::Command;

fn git(dir: &Path, args: &[&str]) -> Option<String> {
    let out = Command::new("git")
        .arg("-C")
        .arg(dir)
        .args(args)
        .output()
        .ok()?;
    if !out.status.success() {
        return None;
    }
    let s = String::from_utf8(out.stdout).ok()?.trim().to_string();
    (!s.is_empty()).then_some(s)
}

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-env-changed=EHPY_COMMIT");
    let dir = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("set by cargo"));
    let commit = std::env::var("EHPY_COMMIT")
        .ok()
        .filter(|c| !c.is_empty())
        .or_else(|| {
            let top = git(&dir, &["rev-parse", "--show-toplevel"])?;
            let same = Path::new(&top).canonicalize().ok()? == dir.canonicalize().ok()?;
            if !same {
                return None;
            }
            // rebuild when HEAD moves: HEAD itself, the branch it names, packed refs
            let mut watch = vec!["HEAD".to_string(), "packed-refs".to_string()];
            watch.extend(git(&dir, &["symbolic-ref", "-q", "HEAD"]));
            for w in watch {
                if let Some(p) = git(
                    &dir,
                    &["rev-parse", "--path-format=absolute", "--git-path", &w],
                ) {
                    if Path::new(&p).exists() {
                        println!("cargo:rerun-if-changed={p}");
                    }
                }
            }
            git(&dir, &["rev-parse", "HEAD"])
        })
        .unwrap_or_else(|| "unknown".to_string());
    println!("cargo:rustc-env=EHPY_COMMIT={commit}");
}
