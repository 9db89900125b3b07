//! Where a dataset keeps its RGB frames (optional, written by `dillo collect --frames`): JPEG files
//! next to the Parquet shards, one folder per episode,
//! `frames/episode_<id>/decision_<d>/<offset>_<camera>.jpg`, where `offset` is the env step within the
//! decision's chunk (0 = o_t, k = o_{t+k}). The collection's frame settings are in `meta/info.json`
//! under `config.collect.frames`.
use std::path::{Path, PathBuf};

/// The folder of one decision step's frames.
pub fn decision_dir(root: &Path, episode_id: u64, decision_index: u32) -> PathBuf {
    root.join("frames")
        .join(format!("episode_{episode_id:06}"))
        .join(format!("decision_{decision_index:03}"))
}

/// The file of one frame.
pub fn frame_path(
    root: &Path,
    episode_id: u64,
    decision_index: u32,
    offset: u32,
    camera: &str,
) -> PathBuf {
    decision_dir(root, episode_id, decision_index).join(format!("{offset:02}_{camera}.jpg"))
}

/// The frames stored for one decision step and camera, as (offset, path), in step order; empty when
/// the dataset has none.
pub fn decision_frames(
    root: &Path,
    episode_id: u64,
    decision_index: u32,
    camera: &str,
) -> Vec<(u32, PathBuf)> {
    let dir = decision_dir(root, episode_id, decision_index);
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return Vec::new();
    };
    let suffix = format!("_{camera}.jpg");
    let mut out: Vec<(u32, PathBuf)> = entries
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let offset = name.strip_suffix(&suffix)?.parse().ok()?;
            Some((offset, e.path()))
        })
        .collect();
    out.sort();
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_are_found_in_step_order_per_camera() {
        let dir = tempfile::tempdir().unwrap();
        for (o, cam) in [
            (5, "corner3"),
            (0, "corner3"),
            (2, "corner3"),
            (0, "topview"),
        ] {
            let p = frame_path(dir.path(), 7, 3, o, cam);
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
            std::fs::write(&p, b"x").unwrap();
        }
        let f = decision_frames(dir.path(), 7, 3, "corner3");
        assert_eq!(f.iter().map(|x| x.0).collect::<Vec<_>>(), vec![0, 2, 5]);
        assert!(f[0]
            .1
            .ends_with("frames/episode_000007/decision_003/00_corner3.jpg"));
        assert_eq!(decision_frames(dir.path(), 7, 3, "topview").len(), 1);
        assert!(decision_frames(dir.path(), 8, 0, "corner3").is_empty());
    }
}
