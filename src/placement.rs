//! Where the loop's processes run: `--cpus auto|none|LIST`.
//!
//! On a small machine the placement decides the latency. Unpinned, the
//! scheduler is free to put the controller on the CPU where the plant is
//! spinning for its input; the controller then runs only when the plant
//! gives up the CPU (after its spin budget, by blocking), so every step
//! pays a blocking wake-up: the adaptive loop measured 65 us p50 unpinned
//! against 3.4 us pinned (BENCHMARKS.md). `auto` therefore puts the plant
//! and the controller on distinct CPUs and the estimator, which never
//! spins, off the controller's CPU.

use serde::{Deserialize, Serialize};

/// The `--cpus` choice.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum CpuChoice {
    /// Distinct CPUs for plant and controller when there are two or more.
    #[default]
    Auto,
    /// Leave placement to the scheduler.
    None,
    /// `plant,controller[,estimator]`.
    List(Vec<usize>),
}

/// Why a `--cpus` value was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PlacementError {
    #[error(
        "--cpus `{0}`: expected auto, none, or a list `PLANT,CONTROLLER[,ESTIMATOR]` of CPU numbers, e.g. 0,1"
    )]
    Syntax(String),
    #[error("--cpus: CPU {cpu} does not exist (this machine has CPUs 0 to {last})")]
    NoSuchCpu { cpu: usize, last: usize },
}

impl std::str::FromStr for CpuChoice {
    type Err = PlacementError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim() {
            "auto" => Ok(CpuChoice::Auto),
            "none" => Ok(CpuChoice::None),
            list => {
                let cpus: Result<Vec<usize>, _> =
                    list.split(',').map(|c| c.trim().parse::<usize>()).collect();
                match cpus {
                    Ok(c) if (2..=3).contains(&c.len()) => Ok(CpuChoice::List(c)),
                    _ => Err(PlacementError::Syntax(s.to_string())),
                }
            }
        }
    }
}

/// The CPU of each process (`None`: unpinned), and how it was chosen.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Placement {
    pub plant: Option<usize>,
    pub controller: Option<usize>,
    pub estimator: Option<usize>,
    /// For people: `plant cpu 0, controller cpu 1, estimator cpu 0 (auto: 2 CPUs)`.
    pub description: String,
}

impl CpuChoice {
    /// The placement on a machine with `ncpus` CPUs.
    pub fn resolve(&self, ncpus: usize) -> Result<Placement, PlacementError> {
        let (plant, controller, estimator, why) = match self {
            CpuChoice::None => (None, None, None, "none: left to the scheduler".to_string()),
            CpuChoice::Auto if ncpus < 2 => (
                None,
                None,
                None,
                "auto: one CPU, nothing to separate".to_string(),
            ),
            // Two CPUs: the estimator shares the plant's CPU (the plant
            // sleeps most of each tick; the controller's CPU stays free).
            CpuChoice::Auto if ncpus == 2 => (Some(0), Some(1), Some(0), "auto: 2 CPUs".into()),
            CpuChoice::Auto => (Some(0), Some(1), Some(2), format!("auto: {ncpus} CPUs")),
            CpuChoice::List(l) => {
                if let Some(&cpu) = l.iter().find(|&&c| c >= ncpus) {
                    return Err(PlacementError::NoSuchCpu {
                        cpu,
                        last: ncpus.saturating_sub(1),
                    });
                }
                (
                    l.first().copied(),
                    l.get(1).copied(),
                    l.get(2).copied(),
                    "as listed".into(),
                )
            }
        };
        let show = |c: Option<usize>| c.map_or("unpinned".to_string(), |c| format!("cpu {c}"));
        Ok(Placement {
            plant,
            controller,
            estimator,
            description: format!(
                "plant {}, controller {}, estimator {} ({why})",
                show(plant),
                show(controller),
                show(estimator)
            ),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_separates_plant_and_controller_and_keeps_the_estimator_off_the_controller() {
        let p = CpuChoice::Auto.resolve(2).unwrap();
        assert_eq!(
            (p.plant, p.controller, p.estimator),
            (Some(0), Some(1), Some(0))
        );
        let p = CpuChoice::Auto.resolve(8).unwrap();
        assert_eq!(
            (p.plant, p.controller, p.estimator),
            (Some(0), Some(1), Some(2))
        );
        let p = CpuChoice::Auto.resolve(1).unwrap();
        assert_eq!((p.plant, p.controller, p.estimator), (None, None, None));
        assert!(p.description.contains("one CPU"), "{}", p.description);
    }

    #[test]
    fn lists_and_bad_values() {
        let c: CpuChoice = "1,0".parse().unwrap();
        let p = c.resolve(2).unwrap();
        assert_eq!(
            (p.plant, p.controller, p.estimator),
            (Some(1), Some(0), None)
        );
        assert_eq!(
            "0,5".parse::<CpuChoice>().unwrap().resolve(2),
            Err(PlacementError::NoSuchCpu { cpu: 5, last: 1 })
        );
        for bad in ["", "x", "0", "0,1,2,3", "0,-1"] {
            assert!(bad.parse::<CpuChoice>().is_err(), "{bad}");
        }
        assert_eq!("none".parse::<CpuChoice>().unwrap(), CpuChoice::None);
    }
}
