//! `--actions frames|pick-place|pick-place-match`, shared by `plan` and `eval`.

use ardup_gpu::models::idm::ActionDecoding;

/// Help text of every `--actions` flag.
pub const HELP: &str = "How the IDM's six readings become the executed actions: \
    `pick-place-match` (CLIPort's action: the pick and place poses read from the frames that \
    show them, executed by the pick-and-place primitive, the turn read by matching the carried \
    object's silhouette in x0 against the last planned frame), `pick-place` (the same with the \
    IDM's own turn; the committed journals of sessions 12-20 used it) or `frames` (each frame's \
    action as read, the paper's decoding; the journals before session 12)";

/// clap value parser: an unknown name is refused listing the choices.
pub fn parse(s: &str) -> Result<ActionDecoding, String> {
    ActionDecoding::parse(s).map_err(|e| e.to_string())
}
