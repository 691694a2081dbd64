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

/// Removes every registered temporary; returns how many existed. Called by the signal handler.
pub fn remove_registered() -> usize {
    let list = REGISTERED.lock().unwrap_or_else(|p| p.into_inner());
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
