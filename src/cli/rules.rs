//! `--rules cliport|strict`, shared by `sim`, `eval` and `plan`.

use ardup_gpu::sim::rules::Rules;

/// Help text of every `--rules` flag.
pub const HELP: &str = "Simulator rules: `cliport` (CLIPort's task rules, step budgets and \
    pick-on-contact primitive; Pack Pair is CLIPort's tiled container) or `strict` (the \
    suite's older, stricter scoring, kept so its journals reproduce); `sim tasks` lists both";

/// clap value parser: an unknown name is refused listing the choices.
pub fn parse(s: &str) -> Result<Rules, String> {
    Rules::parse(s).map_err(|e| e.to_string())
}
