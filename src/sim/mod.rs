//! Tabletop manipulation suite (CLIPort-style tasks): world, kinematics, oracle, datasets, scoring.
