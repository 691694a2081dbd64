//! The eval journal (`--journal FILE`): one JSON line per finished episode, appended and
//! flushed as soon as the episode ends, so that an evaluation of many hours can be stopped
//! and rerun with the same command to go on where it stopped.
//!
//! Every line carries the settings that decide an episode's outcome (the simulator's rules, the action decoding, DDIM steps, guidance and
//! noise seed where the variant samples, batch, image size, and a fingerprint of each weight
//! file). A rerun with other settings is refused rather than mixing two tables in one; lines
//! of other variants or tasks are kept and simply not used. A last line cut short by a kill is removed (that episode is
//! played again).

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::episodes::EpisodeResult;
use crate::error::{Error, Result};
use crate::models::idm::ActionDecoding;
use crate::sim::rules::Rules;

/// What fixes an episode's outcome besides its variant, task and scene seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JournalSettings {
    /// The simulator's rules; lines written before rules were recorded were strict.
    #[serde(default = "Rules::legacy")]
    pub rules: Rules,
    /// DDIM steps, guidance and noise seed; None for a variant that samples nothing
    /// (oracle-video), so its episodes join any table whatever the sampler settings.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub steps: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub guidance: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// How the IDM's readings became actions; lines written before it was recorded executed
    /// the frames' actions.
    #[serde(default = "ActionDecoding::legacy")]
    pub actions: ActionDecoding,
    /// Kernels may take shape-dependent paths, so only the same batch promises the same bits.
    pub batch: usize,
    pub image_size: usize,
    /// Component -> fingerprint of its weight file ("random-init" for a random component).
    pub weights: BTreeMap<String, String>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct Line {
    variant: String,
    task: String,
    settings: JournalSettings,
    result: EpisodeResult,
}

/// The journal of one evaluation: what earlier runs finished, and the file to append to.
pub struct Journal {
    path: PathBuf,
    file: File,
    /// Per variant: the weights differ (the no-AR planner has its own file).
    settings: BTreeMap<String, JournalSettings>,
    done: BTreeMap<(String, String, u64), EpisodeResult>,
}

impl Journal {
    /// Reads `path` if it exists (checking each line's settings against its variant's entry
    /// in `settings`; lines of variants not there are kept unchecked) and opens it for
    /// appending.
    pub fn open(path: &Path, settings: BTreeMap<String, JournalSettings>) -> Result<Journal> {
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(|e| Error::file(path, format!("cannot open the journal: {e}")))?;
        // One writer per journal: a second eval on the same file would play every episode
        // again and append duplicates. The lock goes with the process, also on a kill.
        file.try_lock().map_err(|e| match e {
            std::fs::TryLockError::WouldBlock => Error::file(
                path,
                "another eval is writing this journal (it holds the file's lock); let it \
                 finish, or give another --journal file",
            ),
            std::fs::TryLockError::Error(e) => {
                Error::file(path, format!("cannot lock the journal: {e}"))
            }
        })?;
        drop_cut_line(path)?;
        let done = read_lines(path, &settings)?;
        Ok(Journal {
            path: path.to_path_buf(),
            file,
            settings,
            done,
        })
    }

    /// Episodes of (variant, task) finished earlier, by scene seed.
    pub fn finished(&self, variant: &str, task: &str) -> BTreeMap<u64, EpisodeResult> {
        self.done
            .iter()
            .filter(|((v, t, _), _)| v == variant && t == task)
            .map(|((_, _, seed), r)| (*seed, r.clone()))
            .collect()
    }

    /// The episode of (variant, task, scene seed) if an earlier run finished it.
    pub fn get(&self, variant: &str, task: &str, seed: u64) -> Option<&EpisodeResult> {
        self.done
            .get(&(variant.to_string(), task.to_string(), seed))
    }

    /// Episodes in the journal, all variants and tasks.
    pub fn len(&self) -> usize {
        self.done.len()
    }

    pub fn is_empty(&self) -> bool {
        self.done.is_empty()
    }

    /// Appends one finished episode and flushes it to the file.
    pub fn append(&mut self, variant: &str, task: &str, result: &EpisodeResult) -> Result<()> {
        let settings = self
            .settings
            .get(variant)
            .ok_or_else(|| Error::Invalid(format!("journal: no settings for variant {variant}")))?;
        let line = Line {
            variant: variant.to_string(),
            task: task.to_string(),
            settings: settings.clone(),
            result: result.clone(),
        };
        let text = serde_json::to_string(&line).map_err(|e| Error::Invalid(e.to_string()))?;
        let io = |e: std::io::Error| Error::file(&self.path, format!("cannot append: {e}"));
        self.file
            .write_all(format!("{text}\n").as_bytes())
            .map_err(io)?;
        self.file.sync_data().map_err(io)?;
        self.done.insert(
            (variant.to_string(), task.to_string(), result.seed),
            result.clone(),
        );
        Ok(())
    }
}

/// Several journals read as one record (the shards of one table): episodes are taken from any
/// of them, new ones appended to the first. Every file is checked against the same settings,
/// and an episode that two files hold with different results is an error naming both (the
/// shards overlapped and disagree).
pub struct JournalSet {
    journals: Vec<Journal>,
}

impl JournalSet {
    pub fn open(paths: &[PathBuf], settings: &BTreeMap<String, JournalSettings>) -> Result<Self> {
        let journals: Vec<Journal> = paths
            .iter()
            .map(|p| Journal::open(p, settings.clone()))
            .collect::<Result<_>>()?;
        for (a, ja) in journals.iter().enumerate() {
            for jb in &journals[a + 1..] {
                if ja.path == jb.path {
                    return Err(Error::file(&ja.path, "given twice as --journal"));
                }
                for (key, r) in &ja.done {
                    if jb.done.get(key).is_some_and(|other| !other.replays(r)) {
                        return Err(Error::file(
                            &jb.path,
                            format!(
                                "{} {} seed {} is also in {} with another result: the shards \
                                 overlapped and disagree (other settings or adapters?)",
                                key.0,
                                key.1,
                                key.2,
                                ja.path.display()
                            ),
                        ));
                    }
                }
            }
        }
        Ok(JournalSet { journals })
    }

    pub fn paths(&self) -> Vec<&Path> {
        self.journals.iter().map(|j| j.path.as_path()).collect()
    }

    /// Episodes of (variant, task) finished in any of the journals, by scene seed.
    pub fn finished(&self, variant: &str, task: &str) -> BTreeMap<u64, EpisodeResult> {
        let mut out = BTreeMap::new();
        for j in self.journals.iter().rev() {
            out.extend(j.finished(variant, task));
        }
        out
    }

    pub fn get(&self, variant: &str, task: &str, seed: u64) -> Option<&EpisodeResult> {
        self.journals
            .iter()
            .find_map(|j| j.get(variant, task, seed))
    }

    /// Distinct episodes over all the journals.
    pub fn len(&self) -> usize {
        let mut keys = std::collections::BTreeSet::new();
        for j in &self.journals {
            keys.extend(j.done.keys());
        }
        keys.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Appends to the first journal.
    pub fn append(&mut self, variant: &str, task: &str, result: &EpisodeResult) -> Result<()> {
        match self.journals.first_mut() {
            Some(j) => j.append(variant, task, result),
            None => Err(Error::Invalid("no journal to append to".into())),
        }
    }
}

/// A kill can leave the last line without its newline: that episode is played again, so the
/// partial line is cut off the file.
fn drop_cut_line(path: &Path) -> Result<()> {
    let bytes = std::fs::read(path).map_err(|e| Error::file(path, e.to_string()))?;
    let keep = bytes.iter().rposition(|&b| b == b'\n').map_or(0, |p| p + 1);
    if keep < bytes.len() {
        OpenOptions::new()
            .write(true)
            .open(path)
            .and_then(|f| f.set_len(keep as u64))
            .map_err(|e| Error::file(path, format!("cannot cut the partial last line: {e}")))?;
    }
    Ok(())
}

fn read_lines(
    path: &Path,
    settings: &BTreeMap<String, JournalSettings>,
) -> Result<BTreeMap<(String, String, u64), EpisodeResult>> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| Error::file(path, format!("cannot read the journal: {e}")))?;
    let mut done = BTreeMap::new();
    for (k, raw) in text.lines().enumerate() {
        if raw.trim().is_empty() {
            continue;
        }
        let line: Line = serde_json::from_str(raw).map_err(|e| {
            Error::file(
                path,
                format!("line {}: not an eval journal line: {e}", k + 1),
            )
        })?;
        if let Some(want) = settings.get(&line.variant).filter(|w| **w != line.settings) {
            return Err(Error::file(
                path,
                format!(
                    "line {} ({}): the journal was written with other settings ({}); rerun \
                     with those, or give another --journal file",
                    k + 1,
                    line.variant,
                    differences(&line.settings, want)
                ),
            ));
        }
        done.insert((line.variant, line.task, line.result.seed), line.result);
    }
    Ok(done)
}

/// "steps 10 here 20, ..." for every field that differs.
fn differences(old: &JournalSettings, new: &JournalSettings) -> String {
    let mut out = Vec::new();
    let mut field = |name: &str, a: String, b: String| {
        if a != b {
            out.push(format!("{name} {a} in the journal, {b} now"));
        }
    };
    field("rules", old.rules.to_string(), new.rules.to_string());
    field("actions", old.actions.to_string(), new.actions.to_string());
    field("steps", shown(old.steps), shown(new.steps));
    field("guidance", shown(old.guidance), shown(new.guidance));
    field("seed", shown(old.seed), shown(new.seed));
    field("batch", old.batch.to_string(), new.batch.to_string());
    field(
        "image size",
        old.image_size.to_string(),
        new.image_size.to_string(),
    );
    let components: std::collections::BTreeSet<&String> =
        old.weights.keys().chain(new.weights.keys()).collect();
    for c in components {
        let get = |m: &BTreeMap<String, String>| m.get(c).cloned().unwrap_or("none".into());
        field(
            &format!("{c} weights"),
            get(&old.weights),
            get(&new.weights),
        );
    }
    out.join(", ")
}

/// A setting as the differences name it ("none" where the variant has no such setting).
fn shown<T: ToString>(value: Option<T>) -> String {
    value.map_or_else(|| "none".into(), |v| v.to_string())
}

/// A content fingerprint of a weight file (its length and 64-bit FNV-1a of its bytes): enough
/// to notice retrained or replaced weights between two runs of one evaluation.
pub fn file_fingerprint(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).map_err(|e| Error::file(path, e.to_string()))?;
    let hash = bytes.iter().fold(0xcbf2_9ce4_8422_2325_u64, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    });
    Ok(format!("{} bytes, fnv1a {hash:016x}", bytes.len()))
}
