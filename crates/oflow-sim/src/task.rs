//! The fixed task set: names, descriptions, step limits.

use std::fmt;
use std::str::FromStr;

use crate::env::SimError;

/// A simulator task.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Task {
    /// Move to the marker of the named color.
    Reach,
    /// Push the named block into the named zone.
    Push,
    /// Grasp the named block and place it in the bin.
    PickPlace,
    /// Grasp a block riding a conveyor (speed and direction vary per episode) and place it on
    /// the named zone.
    ConveyorPick,
    /// Catch an object that enters moving toward the gripper and hold it still.
    Handover,
}

impl Task {
    /// Every task, in a fixed order.
    pub const ALL: [Task; 5] = [
        Task::Reach,
        Task::Push,
        Task::PickPlace,
        Task::ConveyorPick,
        Task::Handover,
    ];

    /// The task's command-line and dataset name.
    pub fn name(&self) -> &'static str {
        match self {
            Task::Reach => "reach",
            Task::Push => "push",
            Task::PickPlace => "pick-place",
            Task::ConveyorPick => "conveyor-pick",
            Task::Handover => "handover",
        }
    }

    /// One-line description.
    pub fn description(&self) -> &'static str {
        match self {
            Task::Reach => "move the gripper to the marker of the named color",
            Task::Push => "push the named block into the named zone (closed gripper as a pusher)",
            Task::PickPlace => "grasp the named block and place it in the bin",
            Task::ConveyorPick => {
                "grasp the block riding a conveyor (per-episode speed and direction) and place it on the named zone"
            }
            Task::Handover => {
                "catch the ball that enters moving toward the gripper and hold it still"
            }
        }
    }

    /// Control steps before an episode is cut off as a failure.
    pub fn step_limit(&self) -> u32 {
        match self {
            Task::Reach => 50,
            Task::Push => 160,
            Task::PickPlace => 120,
            Task::ConveyorPick => 150,
            Task::Handover => 80,
        }
    }
}

impl fmt::Display for Task {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Task {
    type Err = SimError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Task::ALL
            .into_iter()
            .find(|t| t.name() == s)
            .ok_or_else(|| SimError::UnknownTask(s.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_unknown_is_refused() {
        for task in Task::ALL {
            assert_eq!(task.name().parse::<Task>().unwrap(), task);
        }
        let err = "stack".parse::<Task>().unwrap_err().to_string();
        assert!(
            err.contains("'stack'") && err.contains("conveyor-pick"),
            "{err}"
        );
    }
}
