//! The three planners of the paper's Table 2 that this engine can run.

use crate::error::{Error, Result};
use crate::pipeline::batch::RegionSource;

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

/// The paper's three rows, the default.
pub const ALL_VARIANTS: [Variant; 3] = [Variant::Ardup, Variant::NoAr, Variant::GtAr];
/// Everything `--variant` accepts.
pub const KNOWN_VARIANTS: [Variant; 4] = [
    Variant::Ardup,
    Variant::NoAr,
    Variant::GtAr,
    Variant::OracleVideo,
];

impl Variant {
    pub fn name(self) -> &'static str {
        match self {
            Variant::Ardup => "ardup",
            Variant::NoAr => "no-ar",
            Variant::GtAr => "gt-ar",
            Variant::OracleVideo => "oracle-video",
        }
    }

    pub fn parse(s: &str) -> Result<Variant> {
        KNOWN_VARIANTS
            .into_iter()
            .find(|v| v.name() == s.trim())
            .ok_or_else(|| {
                Error::Invalid(format!(
                    "unknown variant {s:?}; valid variants: ardup, no-ar, gt-ar, oracle-video"
                ))
            })
    }

    /// Where the planner's active region comes from.
    pub fn region_source(self) -> RegionSource {
        match self {
            Variant::Ardup => RegionSource::Predict,
            Variant::NoAr | Variant::OracleVideo => RegionSource::None,
            Variant::GtAr => RegionSource::Given,
        }
    }

    /// Whether the variant draws diffusion samples, so that steps, guidance and the noise seed
    /// decide its outcome (oracle-video plays the demonstration's frames instead).
    pub fn samples_noise(self) -> bool {
        !matches!(self, Variant::OracleVideo)
    }

    /// Paper wording, for the table.
    pub fn label(self) -> &'static str {
        match self {
            Variant::Ardup => "ARDuP (predicted AR)",
            Variant::NoAr => "w/o active region",
            Variant::GtAr => "GT active region",
            Variant::OracleVideo => "oracle video + IDM",
        }
    }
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
