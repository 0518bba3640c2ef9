//! What inference and the weights loader refuse, as types of their own: [`crate::inference`]
//! reads observations and probes a network's answers with them, and [`crate::weights`]
//! refuses weights whose answers fail the probe.

/// A wrong-sized observation.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("observation field `{field}` has {got} values, expected {expected}")]
pub struct ShapeError {
    pub field: &'static str,
    pub got: usize,
    pub expected: usize,
}

/// Why weights failed [`Policy::probe`]: what the network answered a probe observation.
#[derive(Debug, thiserror::Error)]
pub enum ProbeError {
    /// The probe batch did not fit the network (a shape the loader should have refused).
    #[error("the probe observations: {0}")]
    Shape(#[from] ShapeError),
    /// A probability that is not finite or is negative.
    #[error("probe observation {row}: the policy answers a probability of {p}")]
    Probability { row: usize, p: f32 },
    /// Probabilities that do not sum to 1.
    #[error("probe observation {row}: the policy's probabilities sum to {sum}, not 1")]
    Sum { row: usize, sum: f32 },
}
