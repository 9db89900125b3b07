//! Where the registry-provided files live.
//!
//! `scripts/setup.sh` unpacks the `metaworld==3.1.1` wheel's `metaworld/assets/` folder and the MuJoCo
//! 3.17.0 library into the cache root: `$DILLO_CACHE` if set, else `<repo>/.cache/dillo`.
use std::path::{Path, PathBuf};

use crate::SimError;

/// Environment variable that overrides the cache root.
pub const CACHE_ENV: &str = "DILLO_CACHE";

/// The cache root: `$DILLO_CACHE`, else `.cache/dillo` under the repository (found from this crate's
/// manifest directory at build time, falling back to the current directory).
pub fn cache_root() -> PathBuf {
    if let Some(dir) = std::env::var_os(CACHE_ENV).filter(|d| !d.is_empty()) {
        return PathBuf::from(dir);
    }
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let candidate = repo.join(".cache/dillo");
    if candidate.exists() {
        return candidate;
    }
    PathBuf::from(".cache/dillo")
}

/// The folder holding MetaWorld's `sawyer_xyz/`, `objects/`, `scene/` and `textures/`.
pub fn metaworld_assets_dir() -> PathBuf {
    cache_root().join("metaworld-3.1.1/metaworld/assets")
}

/// Path of a scene XML under the MetaWorld assets, checked to exist.
pub fn metaworld_scene(relative: &str) -> Result<PathBuf, SimError> {
    let path = metaworld_assets_dir().join(relative);
    if path.is_file() {
        Ok(path)
    } else {
        Err(SimError::AssetsMissing { path })
    }
}
