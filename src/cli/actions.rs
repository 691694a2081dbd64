//! `--actions frames|pick-place`, shared by `plan` and `eval`.

use ardup_gpu::models::idm::ActionDecoding;

/// Help text of every `--actions` flag.
pub const HELP: &str = "How the IDM's six readings become the executed actions: `pick-place` \
    (CLIPort's action: the pick and place poses read from the frames that show them, \
    executed by the pick-and-place primitive) or `frames` (each frame's action as read, the \
    paper's decoding; the committed journals before session 12 used it)";

/// clap value parser: an unknown name is refused listing the choices.
pub fn parse(s: &str) -> Result<ActionDecoding, String> {
    ActionDecoding::parse(s).map_err(|e| e.to_string())
}
