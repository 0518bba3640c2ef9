//! The training methods of the paper's Table I, as one type: which preset of the network,
//! whether the A* guide takes some episodes, whether the learning is on-policy.

use crate::config::PolicyConfig;
use std::fmt;
use std::str::FromStr;

/// A training method. `ours` = discrete SAC with the mask as input and as a hard mask, and
/// hybrid A* guidance; the others drop one part each (Table I).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Method {
    /// Mask input and masking, guided.
    Ours,
    /// Mask input and masking, unguided.
    SacAm,
    /// Guided, no mask.
    SacHy,
    /// Plain discrete SAC.
    Sac,
    /// On-policy PPO on the same network.
    Ppo,
}

impl Method {
    pub const ALL: [Method; 5] = [Method::Ours, Method::SacAm, Method::SacHy, Method::Sac, Method::Ppo];

    /// The name on the command line and in the tables.
    pub fn name(self) -> &'static str {
        match self {
            Method::Ours => "ours",
            Method::SacAm => "sac-am",
            Method::SacHy => "sac-hy",
            Method::Sac => "sac",
            Method::Ppo => "ppo",
        }
    }

    /// Whether the A* guide drives some training episodes (hybrid guidance).
    pub fn guided(self) -> bool {
        matches!(self, Method::Ours | Method::SacHy)
    }

    /// Whether it learns from its own fresh rollouts (no replay, no actor-learner split).
    pub fn on_policy(self) -> bool {
        self == Method::Ppo
    }

    /// The network of this method from the configured one: the SAC methods set the mask
    /// input and masking; PPO trains the configured network as it is.
    pub fn policy(self, mut base: PolicyConfig) -> PolicyConfig {
        let (mask_input, masking) = match self {
            Method::Ours | Method::SacAm => (true, true),
            Method::SacHy | Method::Sac => (false, false),
            Method::Ppo => return base,
        };
        base.mask_input = mask_input;
        base.masking = masking;
        base
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// An unknown method name, with the ones there are.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UnknownMethod(pub String);

impl fmt::Display for UnknownMethod {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let names: Vec<&str> = Method::ALL.iter().map(|m| m.name()).collect();
        write!(f, "unknown method {:?}: one of {}", self.0, names.join(", "))
    }
}

impl std::error::Error for UnknownMethod {}

impl FromStr for Method {
    type Err = UnknownMethod;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Method::ALL.into_iter().find(|m| m.name() == s).ok_or_else(|| UnknownMethod(s.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_presets_follow_table_one() {
        for m in Method::ALL {
            assert_eq!(m.name().parse::<Method>(), Ok(m));
        }
        let e = "sac-xy".parse::<Method>().unwrap_err().to_string();
        assert!(e.contains("sac-xy") && e.contains("ours, sac-am, sac-hy, sac, ppo"), "{e}");
        let base = PolicyConfig { mask_input: false, masking: false, ..PolicyConfig::default() };
        assert!(Method::Ours.policy(base.clone()).masking && Method::SacAm.policy(base.clone()).mask_input);
        assert!(!Method::SacHy.policy(PolicyConfig::default()).masking);
        assert_eq!(Method::Ppo.policy(base.clone()), base);
        assert_eq!(Method::ALL.iter().filter(|m| m.guided()).count(), 2);
    }
}
