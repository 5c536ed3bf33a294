//! Finds libjpeg-turbo's static TurboJPEG library (`libturbojpeg.a`), which `src/decode.rs`
//! links so that JPEG frames decode exactly as PIL and OpenCV decode them. Linked statically,
//! the binary needs no JPEG library at run time.
//!
//! Looked up, in order: `LKALERT_TURBOJPEG_LIB_DIR`, `pkg-config --variable=libdir
//! libturbojpeg`, then the usual library folders. On Debian/Ubuntu: `apt-get install
//! libturbojpeg0-dev`.

use std::path::{Path, PathBuf};
use std::process::Command;

const LIB: &str = "libturbojpeg.a";

fn pkg_config_libdir() -> Option<PathBuf> {
    let out = Command::new("pkg-config")
        .args(["--variable=libdir", "libturbojpeg"])
        .output()
        .ok()?;
    let dir = String::from_utf8(out.stdout).ok()?.trim().to_string();
    (out.status.success() && !dir.is_empty()).then(|| PathBuf::from(dir))
}

fn main() {
    println!("cargo:rerun-if-env-changed=LKALERT_TURBOJPEG_LIB_DIR");
    println!("cargo:rerun-if-env-changed=PKG_CONFIG_PATH");
    println!("cargo:rerun-if-changed=build.rs");
    let arch = std::env::var("CARGO_CFG_TARGET_ARCH").unwrap_or_default();
    let multiarch = format!("/usr/lib/{arch}-linux-gnu");
    let candidates: Vec<PathBuf> = std::env::var_os("LKALERT_TURBOJPEG_LIB_DIR")
        .map(PathBuf::from)
        .into_iter()
        .chain(pkg_config_libdir())
        .chain(
            [
                multiarch.as_str(),
                "/usr/lib64",
                "/usr/lib",
                "/usr/local/lib",
                "/opt/libjpeg-turbo/lib64",
            ]
            .iter()
            .map(PathBuf::from),
        )
        .collect();
    match candidates.iter().find(|d| Path::new(d).join(LIB).is_file()) {
        Some(dir) => println!("cargo:rustc-link-search=native={}", dir.display()),
        None => panic!(
            "{LIB} (libjpeg-turbo's TurboJPEG library) was not found in {candidates:?}. Install \
             it (Debian/Ubuntu: `apt-get install libturbojpeg0-dev`) or point \
             LKALERT_TURBOJPEG_LIB_DIR at the folder holding {LIB}."
        ),
    }
}
