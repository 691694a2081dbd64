//! Temporaries that must not outlive an interrupted run. Output folders and atomic writes
//! register the temporary they write into ([`Guard`]) and drop the registration once it is
//! committed or removed; the CLI's SIGINT/SIGTERM/SIGHUP handler ([`remove_registered`]) deletes
//! whatever is still registered before the process exits, so Ctrl-C or a scheduler's kill leaves
//! no half-written `.NAME.tmp-PID` folder or `.tmp` file behind (kill -9 cannot be caught; the
//! next run into the same target removes those, see `pipeline::output`).
//!
//! This is process-wide state because a signal handler has no other way to reach the
//! temporaries of whatever command is running.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

static REGISTERED: Mutex<Vec<(u64, PathBuf)>> = Mutex::new(Vec::new());
static NEXT_ID: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// Registration of one temporary (a file or a folder); dropping it unregisters the path.
#[derive(Debug)]
pub struct Guard {
    id: u64,
}

impl Guard {
    pub fn register(path: &Path) -> Guard {
        let id = NEXT_ID.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let mut list = REGISTERED.lock().unwrap_or_else(|p| p.into_inner());
        list.push((id, path.to_path_buf()));
        Guard { id }
    }
}

impl Drop for Guard {
    fn drop(&mut self) {
        let mut list = REGISTERED.lock().unwrap_or_else(|p| p.into_inner());
        // From the end: guards are mostly dropped newest first, which makes this O(1).
        if let Some(pos) = list.iter().rposition(|(id, _)| *id == self.id) {
            list.remove(pos);
        }
    }
}

/// The temporaries registered now (for tests and diagnostics).
pub fn registered() -> Vec<PathBuf> {
    let list = REGISTERED.lock().unwrap_or_else(|p| p.into_inner());
    list.iter().map(|(_, p)| p.clone()).collect()
}

/// Removes every registered temporary; returns how many existed.
pub fn remove_registered() -> usize {
    sweep(&REGISTERED.lock().unwrap_or_else(|p| p.into_inner()))
}

/// [`remove_registered`] for a process about to exit (the signal handler): the registry stays
/// locked for good, so the command's threads, still running until the exit, cannot register
/// (and so write) another output after the sweep. A write already past its registration may
/// still finish renaming into place; a second sweep after a pause long enough for that one
/// file operation removes it too.
pub fn remove_registered_for_exit() -> usize {
    let list = REGISTERED.lock().unwrap_or_else(|p| p.into_inner());
    let mut removed = sweep(&list);
    std::thread::sleep(std::time::Duration::from_millis(50));
    removed += sweep(&list);
    std::mem::forget(list);
    removed
}

fn sweep(list: &[(u64, PathBuf)]) -> usize {
    let mut removed = 0;
    for (_, p) in list.iter() {
        let gone = if p.is_dir() {
            std::fs::remove_dir_all(p).is_ok()
        } else {
            std::fs::remove_file(p).is_ok()
        };
        removed += usize::from(gone);
    }
    removed
}

#[cfg(test)]
mod tests {
    use super::*;

    // remove_registered() acts on the whole process: no other unit test in this crate may hold
    // a registered temporary (integration tests run in processes of their own).
    #[test]
    fn guards_register_until_dropped_and_removal_deletes_files_and_folders() {
        let dir = std::env::temp_dir().join(format!("ardup-interrupt-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("folder/inner")).unwrap();
        std::fs::write(dir.join("file.tmp"), b"x").unwrap();
        let folder = Guard::register(&dir.join("folder"));
        let file = Guard::register(&dir.join("file.tmp"));
        let kept = Guard::register(&dir.join("never-written"));
        drop(kept);
        let now = registered();
        assert!(now.contains(&dir.join("folder")) && now.contains(&dir.join("file.tmp")));
        assert!(!now.contains(&dir.join("never-written")));
        assert!(remove_registered() >= 2);
        assert!(!dir.join("folder").exists() && !dir.join("file.tmp").exists());
        drop((folder, file));
        assert!(!registered().iter().any(|p| p.starts_with(&dir)));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
