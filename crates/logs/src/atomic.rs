//! Files replaced whole: written beside their target under a name of their own, then renamed,
//! so a reader sees the old file or the whole new one, never a half-written one.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// A temporary name beside `path`, unique to this process and call: `<path>.<pid>-<n>.tmp`.
///
/// Runs side by side (two `simulate` of one dataset, a `train` and an `eval` of one config)
/// write the same files; with one shared `<path>.tmp` they would write into one file and the
/// second rename would fail. Each finishes its own copy and the last rename wins.
pub fn tmp_path(path: &Path) -> PathBuf {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(format!(
        ".{}-{}.tmp",
        std::process::id(),
        NEXT.fetch_add(1, Ordering::Relaxed)
    ));
    PathBuf::from(tmp)
}

/// Replaces `path` with `bytes` through [`tmp_path`] and a rename. On failure the temporary
/// file is removed and `path` is left as it was.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = tmp_path(path);
    std::fs::write(&tmp, bytes)
        .and_then(|()| std::fs::rename(&tmp, path))
        .inspect_err(|_| {
            let _ = std::fs::remove_file(&tmp);
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn temporary_names_are_unique_and_beside_the_target() {
        let a = tmp_path(Path::new("/data/x/dataset.toml"));
        let b = tmp_path(Path::new("/data/x/dataset.toml"));
        assert_ne!(a, b);
        assert_eq!(a.parent(), Some(Path::new("/data/x")));
        let name = a.file_name().and_then(|n| n.to_str()).unwrap_or_default();
        assert!(
            name.starts_with("dataset.toml.") && name.ends_with(".tmp"),
            "{name}"
        );
    }

    #[test]
    fn replaces_the_file_and_leaves_nothing_behind() {
        let dir = std::env::temp_dir().join(format!("sf-atomic-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("f.json");
        write_atomic(&path, b"old").unwrap();
        write_atomic(&path, b"new").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"new");
        let left: Vec<_> = std::fs::read_dir(&dir).unwrap().collect();
        assert_eq!(left.len(), 1, "a temporary file was left: {left:?}");
        // A missing folder fails, and no temporary file appears anywhere.
        let missing = dir.join("no-such-dir").join("f.json");
        assert!(write_atomic(&missing, b"x").is_err());
        assert!(!missing.exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
