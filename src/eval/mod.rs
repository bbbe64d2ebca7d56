//! Evaluation: error metrics ([`metrics`]: NME, AUC, jitter, e3D, rotation error), synthetic
//! talking heads with exact truth ([`synth`]), the ICT 3D face model and its sequences
//! ([`ict`]), and the statistical mean face the synthetic heads wear ([`meanface`]).

pub mod ict;
pub mod meanface;
pub mod metrics;
pub mod synth;
