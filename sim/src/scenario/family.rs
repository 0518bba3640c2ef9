//! The names of the scene families, and nothing else: this module imports nothing of the
//! crate, so the config (which weighs the families) and the generators (which build them)
//! both depend on it without an import circle.
//!
//! The discriminants are explicit because they seed the scenes: scene `i` of a family is
//! drawn from a seed mixed with `family as u64` ([`super::families::family_member`]), so a
//! family's number must never change, and a new family takes the next free one.

/// A family of scenes (docs/SCENARIOS.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u8)]
pub enum Family {
    Corridor = 0,
    Room = 1,
    Clutter = 2,
    Pocket = 3,
    DeadEnd = 4,
    Ring = 5,
    Mix = 6,
    Doorway = 7,
    Bed = 8,
    Dense = 9,
    Partition = 10,
    /// A dining table with chairs pushed in around it, the start under the table or a chair.
    Dining = 11,
    /// The dining corner packed tight: chairs centimetres apart, the way out 0.4-0.6 m wide.
    Chairs = 12,
    /// A dead-end slot the robot's width + 0.08-0.40 m wide, 0.6-3 m deep, the robot deep
    /// inside facing the end or sideways: reverse out, or turn where it is wide enough.
    Slot = 13,
    /// The validation family: a maze of square cells out of a spanning tree, the start in a
    /// dead end. Never trained on, never chosen by (docs/TRAINING.md).
    Maze = 14,
}

impl Family {
    /// The families `escape train` draws from.
    pub const TRAINING: [Family; 11] = [
        Family::Corridor,
        Family::Room,
        Family::Clutter,
        Family::Pocket,
        Family::DeadEnd,
        Family::Ring,
        Family::Mix,
        Family::Partition,
        Family::Dining,
        Family::Chairs,
        Family::Slot,
    ];
    /// The families of the out-of-distribution suite (`escape scenarios suite`), fixed so
    /// that its figures stay comparable from one round to the next: every walk-first
    /// family that existed when it was first reported. It has been tuned on.
    pub const SUITE: [Family; 12] = [
        Family::Room,
        Family::Clutter,
        Family::Pocket,
        Family::DeadEnd,
        Family::Ring,
        Family::Mix,
        Family::Partition,
        Family::Dining,
        Family::Chairs,
        Family::Doorway,
        Family::Bed,
        Family::Dense,
    ];
    /// The narrow-passage families of issue #42 (`escape scenarios narrow`): trained on,
    /// reported on their own.
    pub const NARROW: [Family; 1] = [Family::Slot];
    /// The promotion gate's families (`escape scenarios gate`): the suite's and the narrow
    /// ones, drawn from seeds of their own (`GATE_SALT`), so that no recipe was tuned on
    /// its scenes.
    pub const GATE: [Family; Family::SUITE.len() + Family::NARROW.len()] = {
        let mut all = [Family::Room; Family::SUITE.len() + Family::NARROW.len()];
        let mut i = 0;
        while i < all.len() {
            all[i] = if i < Family::SUITE.len() {
                Family::SUITE[i]
            } else {
                Family::NARROW[i - Family::SUITE.len()]
            };
            i += 1;
        }
        all
    };
    /// The validation family (`escape scenarios validation`): never trained on, never used
    /// to choose a checkpoint or a recipe.
    pub const VALIDATION: [Family; 1] = [Family::Maze];
    /// The out-of-distribution families: never in training.
    pub const HELD_OUT: [Family; 3] = [Family::Doorway, Family::Bed, Family::Dense];

    pub fn as_str(self) -> &'static str {
        match self {
            Family::Corridor => "corridor",
            Family::Room => "room",
            Family::Clutter => "clutter",
            Family::Pocket => "pocket",
            Family::DeadEnd => "deadend",
            Family::Ring => "ring",
            Family::Mix => "mix",
            Family::Partition => "partition",
            Family::Doorway => "doorway",
            Family::Bed => "bed",
            Family::Dense => "dense",
            Family::Dining => "dining",
            Family::Chairs => "chairs",
            Family::Slot => "slot",
            Family::Maze => "maze",
        }
    }

    pub fn parse(s: &str) -> Option<Family> {
        Self::TRAINING
            .into_iter()
            .chain(Self::HELD_OUT)
            .chain(Self::VALIDATION)
            .find(|f| f.as_str().eq_ignore_ascii_case(s))
    }

    /// Never trained on: the out-of-distribution families and the validation family.
    pub fn held_out(self) -> bool {
        Self::HELD_OUT.contains(&self) || Self::VALIDATION.contains(&self)
    }
}

#[cfg(test)]
mod tests {
    use super::Family;

    #[test]
    fn discriminants_are_the_seeds_of_old_scenes() {
        // Changing one of these changes every scene of that family (and the suite).
        let want = [
            (Family::Corridor, 0),
            (Family::Room, 1),
            (Family::Clutter, 2),
            (Family::Pocket, 3),
            (Family::DeadEnd, 4),
            (Family::Ring, 5),
            (Family::Mix, 6),
            (Family::Doorway, 7),
            (Family::Bed, 8),
            (Family::Dense, 9),
            (Family::Partition, 10),
            (Family::Dining, 11),
            (Family::Chairs, 12),
            (Family::Slot, 13),
            (Family::Maze, 14),
        ];
        for (f, n) in want {
            assert_eq!(f as u64, n, "{f:?}");
            assert_eq!(Family::parse(f.as_str()), Some(f));
        }
    }
}
