//! Compiles `proto/rovlab/v1/rovlab.proto` and `cosim.proto` with protox (no system `protoc`) and writes the file
//! descriptor set that server reflection serves. Also records the git commit as the code version.

use std::path::PathBuf;
use std::process::Command;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=../proto");
    println!("cargo:rerun-if-changed=../migrations/sqlite");
    println!("cargo:rerun-if-changed=../migrations/postgres");
    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);
    let descriptor_path = out_dir.join("rovlab_descriptor.bin");

    let file_descriptors = protox::compile(
        ["rovlab/v1/rovlab.proto", "rovlab/v1/cosim.proto"],
        ["../proto"],
    )?;
    std::fs::write(
        &descriptor_path,
        prost::Message::encode_to_vec(&file_descriptors),
    )?;
    tonic_prost_build::configure()
        .build_server(true)
        .build_client(true)
        .compile_fds(file_descriptors)?;

    // The code version stored with every run: the commit the server was built from, when known,
    // marked `+modified` when tracked files differ from it (a stored result is then not
    // reproducible from the commit alone). Rerun when the commit moves or any source compiled into
    // the server changes; only paths that exist are named, since a missing one would make cargo
    // rerun this script on every build.
    for path in [
        "../.git/HEAD",
        "../.git/refs/heads",
        "../.git/index",
        "src",
        "assets",
        "../sim/src",
        "../sim/data",
        "../plots/src",
        "../Cargo.lock",
    ] {
        if std::path::Path::new(path).exists() {
            println!("cargo:rerun-if-changed={path}");
        }
    }
    let git = |args: &[&str]| {
        Command::new("git")
            .args(args)
            .output()
            .ok()
            .filter(|output| output.status.success())
            .map(|output| String::from_utf8_lossy(&output.stdout).trim().to_string())
    };
    let commit = match git(&["rev-parse", "--short=12", "HEAD"]) {
        Some(commit) => match git(&[
            // Without optional locks `git status` does not rewrite .git/index, which this script
            // watches (else every build after a status refresh would rerun it).
            "--no-optional-locks",
            "status",
            "--porcelain",
            "--untracked-files=no",
        ]) {
            Some(changes) if !changes.is_empty() => format!("{commit}+modified"),
            _ => commit,
        },
        None => "unknown".to_string(),
    };
    println!("cargo:rustc-env=ROVLAB_GIT_COMMIT={commit}");
    Ok(())
}
