//! A step that fails is rolled back, not kept: the vocabulary of [`crate::tissue::Tissue`]'s
//! transactional step — what can go wrong ([`crate::sim::Rejected`]), what was done about it
//! ([`Action`]), the running counts ([`Recoveries`]) — and the faults a drill injects on purpose
//! ([`Fault`]: `--fault nan-contact@120`, `solver-stall@80x4`, `dt100@200`).
//!
//! The order of remedies for a failed step: (1) roll back to the state before it and retry in 2,
//! 4, then 8 sub-steps of dt/n (an implicit step that a large motion or a stiff contact made too
//! big usually goes through in smaller ones); (2) if it still fails and the step before it cut,
//! undo that cut (the grid, the surface and the state as before it) — a cut that leaves an
//! element the solver cannot handle is the likeliest cause that smaller steps do not cure;
//! (3) otherwise hold the body where it was, at rest, for this step. The node goes on in every
//! case: a session with a hand in the loop must not end on one bad step.

use std::fmt;

/// How many times a failed step is retried, each in twice as many sub-steps (2, 4, 8).
pub const RETRIES: u32 = 3;

/// What was done about a step that failed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Action {
    /// Rolled back and retried in this many sub-steps, which went through.
    Split(u32),
    /// The previous step's cut was undone (its voxels and faces whole again).
    CutUndone,
    /// Nothing went through: the body was held where it was, at rest.
    Held,
}

impl fmt::Display for Action {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Action::Split(n) => write!(f, "rolled back and retried in {n} sub-steps of dt/{n}"),
            Action::CutUndone => f.write_str("rolled back; the previous step's cut undone"),
            Action::Held => f.write_str("rolled back; the body held at rest for this step"),
        }
    }
}

/// One recovered step: the step, why its first try was rejected, and what was done.
#[derive(Clone, Debug, PartialEq)]
pub struct Recovered {
    pub step: u64,
    pub reason: String,
    pub action: Action,
}

/// Running counts of recovered steps, by remedy.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct Recoveries {
    /// Steps that went through in sub-steps.
    pub split: u64,
    /// Cuts undone.
    pub cuts_undone: u64,
    /// Steps in which the body was held.
    pub held: u64,
}

impl Recoveries {
    pub fn count(&mut self, a: Action) {
        match a {
            Action::Split(_) => self.split += 1,
            Action::CutUndone => self.cuts_undone += 1,
            Action::Held => self.held += 1,
        }
    }

    pub fn total(&self) -> u64 {
        self.split + self.cuts_undone + self.held
    }
}

impl fmt::Display for Recoveries {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} retried in sub-steps, {} cuts undone, {} held",
            self.split, self.cuts_undone, self.held
        )
    }
}

/// A fault to inject (drills and tests).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FaultKind {
    /// The first contact's force and stiffness NaN (no contact: a free node's external force).
    NanContact,
    /// The linear solver cannot converge: one block-Jacobi CG iteration to a tolerance of 1e-300.
    SolverStall,
    /// The time step ×100.
    Dt100,
}

impl FaultKind {
    pub const ALL: [FaultKind; 3] = [
        FaultKind::NanContact,
        FaultKind::SolverStall,
        FaultKind::Dt100,
    ];

    pub fn name(self) -> &'static str {
        match self {
            FaultKind::NanContact => "nan-contact",
            FaultKind::SolverStall => "solver-stall",
            FaultKind::Dt100 => "dt100",
        }
    }
}

/// `KIND@STEP` or `KIND@STEPxTRIES`: the fault at the fem's step STEP (1 = its first), in the
/// first TRIES tries of that step (default 1: the retry goes through; more than
/// [`RETRIES`] fail every retry too).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Fault {
    pub kind: FaultKind,
    pub step: u64,
    pub tries: u32,
}

impl Fault {
    /// Whether try `attempt` (0 = the first) of step `step` gets it.
    pub fn hits(&self, step: u64, attempt: u32) -> bool {
        self.step == step && attempt < self.tries
    }
}

impl fmt::Display for Fault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}@{}", self.kind.name(), self.step)?;
        if self.tries != 1 {
            write!(f, "x{}", self.tries)?;
        }
        Ok(())
    }
}

impl std::str::FromStr for Fault {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let kinds = || {
            FaultKind::ALL
                .iter()
                .map(|k| k.name())
                .collect::<Vec<_>>()
                .join(", ")
        };
        let (kind, at) = s
            .split_once('@')
            .ok_or_else(|| format!("`{s}`: expected KIND@STEP[xTRIES], KIND one of {}", kinds()))?;
        let kind = FaultKind::ALL
            .into_iter()
            .find(|k| k.name() == kind)
            .ok_or_else(|| {
                format!(
                    "`{s}`: unknown fault `{kind}` (expected one of {})",
                    kinds()
                )
            })?;
        let (step, tries) = match at.split_once('x') {
            Some((a, b)) => (a, b),
            None => (at, "1"),
        };
        let step: u64 = step
            .parse()
            .ok()
            .filter(|&n| n >= 1)
            .ok_or_else(|| format!("`{s}`: step `{step}`: expected a step number ≥ 1"))?;
        let tries: u32 = tries
            .parse()
            .ok()
            .filter(|&n| n >= 1)
            .ok_or_else(|| format!("`{s}`: tries `{tries}`: expected a count ≥ 1"))?;
        Ok(Fault { kind, step, tries })
    }
}

impl serde::Serialize for Fault {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> serde::Deserialize<'de> for Fault {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn faults_parse_print_back_and_bad_ones_say_why() {
        for s in ["nan-contact@12", "solver-stall@3x4", "dt100@1"] {
            assert_eq!(s.parse::<Fault>().unwrap().to_string(), s);
        }
        let f: Fault = "solver-stall@3x4".parse().unwrap();
        assert!(f.hits(3, 3) && !f.hits(3, 4) && !f.hits(2, 0));
        assert!("nan@3"
            .parse::<Fault>()
            .unwrap_err()
            .contains("unknown fault `nan` (expected one of nan-contact, solver-stall, dt100)"));
        assert!("dt100@0".parse::<Fault>().unwrap_err().contains("step `0`"));
        assert!("dt100".parse::<Fault>().unwrap_err().contains("KIND@STEP"));
        assert!("dt100@4x0"
            .parse::<Fault>()
            .unwrap_err()
            .contains("tries `0`"));
    }
}
