//! The planners of the paper's Table 2 that this engine can run, and the oracle-video ceiling:
//! one table of their facts ([`VARIANTS`]).

use crate::error::{Error, Result};
use crate::pipeline::batch::RegionSource;
use crate::pipeline::models::{
    ACTIVE_REGION_FILE, IDM_FILE, PLANNER_FILE, PLANNER_NO_AR_FILE, VAE_FILE,
};

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Variant {
    /// psi predicts the active region, phi plans from it (ARDuP).
    Ardup,
    /// A planner trained without active regions; psi is skipped.
    NoAr,
    /// phi plans from the simulator's ground-truth active region; psi is skipped.
    GtAr,
    /// No planner: the demonstration's own future frames go through the VAE and the IDM
    /// (privileged). The ceiling that action decoding puts on every planner.
    OracleVideo,
}

/// Which planner a variant runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlannerChoice {
    /// phi (`planner.safetensors`) through the batch planner.
    Planner,
    /// The planner trained without regions (`planner_no_ar.safetensors`).
    PlannerNoAr,
    /// No diffusion: the demonstration's own future frames (`eval::demo_video`).
    DemonstrationVideo,
}

/// Everything about a variant that the runner, the errors, the report and the CLI help read:
/// one row per variant, so adding one is adding a row (and its planner, if new).
#[derive(Debug, Clone, Copy)]
pub struct VariantSpec {
    pub variant: Variant,
    /// `--variant` and journal name.
    pub name: &'static str,
    /// Paper wording, for the table.
    pub label: &'static str,
    /// Where the planner's active region comes from.
    pub region: RegionSource,
    pub planner: PlannerChoice,
    /// Weight files it reads from the weights folder.
    pub files: &'static [&'static str],
    /// One line for `eval --help`.
    pub help: &'static str,
}

/// Every variant `--variant` accepts, in the report's order.
pub const VARIANTS: [VariantSpec; 4] = [
    VariantSpec {
        variant: Variant::Ardup,
        name: "ardup",
        label: "ARDuP (predicted AR)",
        region: RegionSource::Predict,
        planner: PlannerChoice::Planner,
        files: &[VAE_FILE, ACTIVE_REGION_FILE, PLANNER_FILE, IDM_FILE],
        help: "psi predicts the active region, phi plans from it",
    },
    VariantSpec {
        variant: Variant::NoAr,
        name: "no-ar",
        label: "w/o active region",
        region: RegionSource::None,
        planner: PlannerChoice::PlannerNoAr,
        files: &[VAE_FILE, PLANNER_NO_AR_FILE, IDM_FILE],
        help: "the planner trained without active regions",
    },
    VariantSpec {
        variant: Variant::GtAr,
        name: "gt-ar",
        label: "GT active region",
        region: RegionSource::Given,
        planner: PlannerChoice::Planner,
        files: &[VAE_FILE, PLANNER_FILE, IDM_FILE],
        help: "phi plans from the simulator's ground-truth active region",
    },
    VariantSpec {
        variant: Variant::OracleVideo,
        name: "oracle-video",
        label: "oracle video + IDM",
        region: RegionSource::None,
        planner: PlannerChoice::DemonstrationVideo,
        files: &[VAE_FILE, IDM_FILE],
        help: "the demonstration's own frames through the VAE and IDM: the action-decoding ceiling",
    },
];

/// The paper's three rows, the default.
pub const ALL_VARIANTS: [Variant; 3] = [Variant::Ardup, Variant::NoAr, Variant::GtAr];

impl Variant {
    pub fn spec(self) -> &'static VariantSpec {
        VARIANTS
            .iter()
            .find(|s| s.variant == self)
            .expect("every variant has a row in VARIANTS")
    }

    pub fn name(self) -> &'static str {
        self.spec().name
    }

    pub fn parse(s: &str) -> Result<Variant> {
        VARIANTS
            .iter()
            .find(|v| v.name == s.trim())
            .map(|v| v.variant)
            .ok_or_else(|| {
                let names: Vec<&str> = VARIANTS.iter().map(|v| v.name).collect();
                Error::Invalid(format!(
                    "unknown variant {s:?}; valid variants: {}",
                    names.join(", ")
                ))
            })
    }

    /// Where the planner's active region comes from.
    pub fn region_source(self) -> RegionSource {
        self.spec().region
    }

    /// Whether the variant draws diffusion samples, so that steps, guidance and the noise seed
    /// decide its outcome (oracle-video plays the demonstration's frames instead).
    pub fn samples_noise(self) -> bool {
        self.spec().planner != PlannerChoice::DemonstrationVideo
    }

    /// Paper wording, for the table.
    pub fn label(self) -> &'static str {
        self.spec().label
    }
}

/// `eval --variant`'s help: every row's name and line, and the default.
pub fn help() -> String {
    let rows: Vec<String> = VARIANTS
        .iter()
        .map(|v| format!("`{}`: {}", v.name, v.help))
        .collect();
    let default: Vec<&str> = ALL_VARIANTS.iter().map(|v| v.name()).collect();
    format!(
        "{}. Repeat the flag or give a comma list (default: {})",
        rows.join("; "),
        default.join(", ")
    )
}

/// Parses names (each may itself be a comma list); empty means all three. Duplicates are
/// dropped, first mention kept, so the table follows the order asked for.
pub fn parse_list(names: &[String]) -> Result<Vec<Variant>> {
    let mut out = Vec::new();
    for part in names.iter().flat_map(|n| n.split(',')) {
        if part.trim().is_empty() {
            continue;
        }
        let v = Variant::parse(part)?;
        if !out.contains(&v) {
            out.push(v);
        }
    }
    if out.is_empty() {
        out = ALL_VARIANTS.to_vec();
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_variant_has_one_row_and_the_table_is_what_the_cli_reads() {
        for spec in &VARIANTS {
            assert_eq!(spec.variant.spec().name, spec.name, "one row per variant");
            assert_eq!(Variant::parse(spec.name).unwrap(), spec.variant);
            assert!(help().contains(&format!("`{}`", spec.name)), "{}", help());
            assert!(spec.files.contains(&VAE_FILE) && spec.files.contains(&IDM_FILE));
        }
        let e = Variant::parse("nope").unwrap_err().to_string();
        assert!(e.contains("oracle-video"), "{e}");
        assert!(!Variant::OracleVideo.samples_noise() && Variant::GtAr.samples_noise());
        assert_eq!(parse_list(&[]).unwrap(), ALL_VARIANTS);
    }
}
