//! Declared access, enforced: while a stage runs (and prepares), the store and the resources check every column
//! and resource lookup against the accesses the stage declared. A lookup of an undeclared column, or a mutable
//! lookup of one declared only as read, fails with [`Undeclared`] naming the stage and the column, and the
//! pipeline turns it into a run error even when the stage swallowed the lookup's error (an optional read with
//! `.ok()`). So the schedule, which is built from the declarations, can be trusted.
//!
//! The check is per lookup (a stage looks its columns up once per step or solver iteration), never per particle:
//! the inner loops run over plain slices as before.

use std::sync::{Arc, Mutex};

use crate::phase::Phase;
use crate::stage::{Access, Mode};

/// A lookup outside the declared accesses.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Undeclared {
    pub stage: String,
    /// `lava.temperature` or `resource:neighbors`.
    pub target: String,
    /// The lookup wanted to write (a mutable borrow).
    pub write: bool,
    /// What the stage declared for the target (`None`: nothing).
    pub declared: Option<Mode>,
}

impl std::error::Error for Undeclared {}

impl std::fmt::Display for Undeclared {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let what = if self.write { "writes" } else { "reads" };
        match self.declared {
            None => write!(
                f,
                "stage `{}` {what} {}, which it does not declare in its accesses (a bug of the stage: the schedule \
                 cannot order it)",
                self.stage, self.target
            ),
            Some(m) => write!(
                f,
                "stage `{}` {what} {}, which it declares only as {} (a bug of the stage: the schedule cannot order \
                 it)",
                self.stage,
                self.target,
                m.name()
            ),
        }
    }
}

/// The accesses of the stage that runs now, shared by the three phase stores and the resources.
#[derive(Debug)]
pub struct AccessGuard {
    stage: String,
    /// (target key, mode) of every declared access.
    allowed: Vec<((u8, &'static str), Mode)>,
    /// The first violation since the guard was armed.
    violation: Mutex<Option<Undeclared>>,
}

impl AccessGuard {
    pub fn new(stage: &str, accesses: &[Access]) -> Arc<Self> {
        Arc::new(AccessGuard {
            stage: stage.to_string(),
            allowed: accesses.iter().map(|a| (a.target.key(), a.mode)).collect(),
            violation: Mutex::new(None),
        })
    }

    /// Whether the stage may look up the target with this key (`write`: mutably). Reads need any declaration
    /// but `emit` (which sets new particles only); writes need `write` or `accumulate`. On refusal, what was
    /// declared for the target.
    fn permits(&self, code: u8, name: &str, write: bool) -> Result<(), Option<Mode>> {
        let mut declared = None;
        for &((c, n), m) in &self.allowed {
            if c != code || n != name {
                continue;
            }
            let ok = match m {
                Mode::Write | Mode::Accumulate => true,
                Mode::Read | Mode::ReadIfPresent => !write,
                Mode::Emit => false,
            };
            if ok {
                return Ok(());
            }
            declared = Some(m);
        }
        Err(declared)
    }

    /// Checks a lookup of target `label` with key (`code`, `name`); records and returns a violation.
    fn check(&self, code: u8, name: &str, write: bool, label: impl FnOnce() -> String) -> Result<(), Undeclared> {
        self.permits(code, name, write).map_err(|declared| {
            let v = Undeclared { stage: self.stage.clone(), target: label(), write, declared };
            let mut slot = self.violation.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            slot.get_or_insert_with(|| v.clone());
            v
        })
    }

    /// The first violation since the last call (and clears it).
    pub fn take_violation(&self) -> Option<Undeclared> {
        self.violation.lock().unwrap_or_else(std::sync::PoisonError::into_inner).take()
    }
}

/// Where a store or the resources hold the armed guard. Clones of a store are unguarded.
#[derive(Debug, Default)]
pub(crate) struct GuardSlot(pub(crate) Option<Arc<AccessGuard>>);

impl Clone for GuardSlot {
    fn clone(&self) -> Self {
        GuardSlot(None)
    }
}

impl GuardSlot {
    #[inline]
    pub(crate) fn check_attr(&self, phase: Phase, attr: &str, write: bool) -> Result<(), Undeclared> {
        match &self.0 {
            None => Ok(()),
            Some(g) => g.check(phase as u8, attr, write, || format!("{phase}.{attr}")),
        }
    }

    #[inline]
    pub(crate) fn check_resource(&self, name: &str, write: bool) -> Result<(), Undeclared> {
        match &self.0 {
            None => Ok(()),
            Some(g) => g.check(u8::MAX, name, write, || format!("resource:{name}")),
        }
    }
}
