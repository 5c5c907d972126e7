//! The stage graph: a petgraph DAG built from declared accesses, plus explicit `after = [...]` edges.
//!
//! Rules, per target (attribute or resource), walking the stages in file order:
//! * read-after-write: every reader depends on the last writers (the last `Write`, or every `Accumulate` since);
//! * write-after-read: a writer depends on the readers since the previous write;
//! * write-after-write: follows file order; when nothing else orders the two writers it is an *ambiguity*,
//!   reported at the scene's level (ignore / warn / error);
//! * accumulate: accumulators need no order among themselves; they follow the last `Write` and precede the next
//!   reader or writer;
//! * emit: sets attributes of new particles that join at the step boundary, so it adds no edge; it provides the
//!   attribute for the missing-input check.
//!
//! The order is a topological sort that keeps file order where the graph allows; stages of the same
//! [`Schedule::waves`] level have no dependency between them.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt;

use petgraph::algo::{has_path_connecting, tarjan_scc};
use petgraph::graph::{DiGraph, NodeIndex};
use thiserror::Error;

use crate::phase::Phase;
use crate::scene::Ambiguity;
use crate::stage::{Access, Mode, Target};

/// A stage as the scheduler sees it.
#[derive(Clone, Debug)]
pub struct StageNode {
    pub name: String,
    pub type_name: String,
    pub accesses: Vec<Access>,
    pub after: Vec<String>,
}

/// Why one stage runs before another.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum EdgeReason {
    /// The later stage reads what the earlier one wrote.
    ReadAfterWrite(String),
    /// The later stage overwrites what the earlier one read.
    WriteAfterRead(String),
    /// Both write it; file order decides.
    WriteAfterWrite(String),
    /// `after = [...]` in the pipeline file.
    Explicit,
}

impl fmt::Display for EdgeReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            EdgeReason::ReadAfterWrite(t) => write!(f, "reads {t}"),
            EdgeReason::WriteAfterRead(t) => write!(f, "overwrites {t} after it is read"),
            EdgeReason::WriteAfterWrite(t) => write!(f, "writes {t} after"),
            EdgeReason::Explicit => write!(f, "after"),
        }
    }
}

/// Schedule build errors, rendered with stage names, never node indices.
#[derive(Debug, Error, PartialEq)]
pub enum ScheduleError {
    #[error("cycle: {} (via {})", .stages.join(" -> "), .ties.join(", "))]
    Cycle { stages: Vec<String>, ties: Vec<String> },
    #[error(
        "stages `{first}` and `{second}` both write {target} with no order between them; add `after = [\"{first}\"]` to `{second}` (or set scene.ambiguity = \"warn\")"
    )]
    Ambiguity { first: String, second: String, target: String },
    #[error("stage `{stage}`: `after` names `{missing}`, which is not a stage of this pipeline (stages: {known})")]
    UnknownAfter { stage: String, missing: String, known: String },
    #[error("two stages are named `{name}`: give one of them another `name = \"...\"`")]
    DuplicateName { name: String },
    #[error(
        "stage name {name:?} {problem}: a name is also a folder of the output, so it takes 1 to {MAX_NAME_LEN} letters, digits, `_` or `-`"
    )]
    BadName { name: String, problem: &'static str },
    #[error("stage `{stage}`: `after` names the stage itself")]
    AfterItself { stage: String },
    #[error("stage `{stage}` reads {target}, which no block initialises and no stage writes{}", providers_hint(.providers))]
    MissingInput { stage: String, target: String, providers: Vec<String> },
}

/// The longest stage name.
pub const MAX_NAME_LEN: usize = 64;

/// Why `name` cannot name a stage, if it cannot: stage names become folders and file names of the run's output
/// (`<out>/<stage>/00001.png`, `<out>/<stage>.mp4`), so they are identifiers: never empty, absolute, `..`, a
/// path separator or a control character.
pub fn name_problem(name: &str) -> Option<&'static str> {
    if name.is_empty() {
        Some("is empty")
    } else if name.len() > MAX_NAME_LEN {
        Some("is too long")
    } else if !name.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-') {
        Some("has a character other than a letter, digit, `_` or `-`")
    } else {
        None
    }
}

fn providers_hint(p: &[String]) -> String {
    if p.is_empty() { String::new() } else { format!("; stage types that write it: {}", p.join(", ")) }
}

/// A warning the schedule found (an ambiguity at level `warn`).
#[derive(Clone, Debug, PartialEq)]
pub struct ScheduleWarning(pub String);

/// The checked stage order.
#[derive(Debug, Clone)]
pub struct Schedule {
    /// Stage indices (file order numbering) in execution order.
    pub order: Vec<usize>,
    /// Dependencies: (earlier, later, reasons).
    pub edges: Vec<(usize, usize, Vec<EdgeReason>)>,
    /// Level of each stage (0 = no predecessor); stages of one level are independent.
    pub waves: Vec<usize>,
    pub warnings: Vec<ScheduleWarning>,
    /// Targets some stage accumulates into (zeroed at the start of every step), with their definitions.
    pub accumulated: Vec<Target>,
}

/// Builds the schedule. `initialised` are the (phase, attribute) pairs the scene's blocks fill before step 0.
/// `providers` names, for an attribute label, the stage types that could write it (for the missing-input hint).
pub fn build(
    nodes: &[StageNode],
    initialised: &BTreeSet<(Phase, String)>,
    ambiguity: Ambiguity,
    providers: &dyn Fn(&Target) -> Vec<String>,
) -> Result<Schedule, ScheduleError> {
    let mut names = BTreeMap::new();
    for (i, n) in nodes.iter().enumerate() {
        if let Some(problem) = name_problem(&n.name) {
            return Err(ScheduleError::BadName { name: n.name.clone(), problem });
        }
        if n.after.contains(&n.name) {
            return Err(ScheduleError::AfterItself { stage: n.name.clone() });
        }
        if names.insert(n.name.as_str(), i).is_some() {
            return Err(ScheduleError::DuplicateName { name: n.name.clone() });
        }
    }

    // Missing inputs: a read of something that nothing provides.
    for n in nodes {
        for a in n.accesses.iter().filter(|a| a.mode == Mode::Read) {
            let provided_by_stage =
                nodes.iter().any(|m| m.accesses.iter().any(|b| !b.mode.is_read() && b.target.key() == a.target.key()));
            let initialised = match a.target {
                Target::Attr { phase, attr } => initialised.contains(&(phase, attr.name.to_string())),
                Target::Resource(_) => false,
            };
            if !provided_by_stage && !initialised {
                return Err(ScheduleError::MissingInput {
                    stage: n.name.clone(),
                    target: a.target.label(),
                    providers: providers(&a.target),
                });
            }
        }
    }

    let mut graph: DiGraph<usize, Vec<EdgeReason>> = DiGraph::new();
    let idx: Vec<NodeIndex> = (0..nodes.len()).map(|i| graph.add_node(i)).collect();
    let mut edges: BTreeMap<(usize, usize), Vec<EdgeReason>> = BTreeMap::new();
    let add = |edges: &mut BTreeMap<(usize, usize), Vec<EdgeReason>>, a: usize, b: usize, r: EdgeReason| {
        if a != b {
            let e = edges.entry((a, b)).or_default();
            if !e.contains(&r) {
                e.push(r);
            }
        }
    };

    // Group accesses per target, in file order.
    type Uses = (Target, Vec<(usize, Mode)>);
    let mut per_target: BTreeMap<(u8, &'static str), Uses> = BTreeMap::new();
    for (i, n) in nodes.iter().enumerate() {
        for a in n.accesses.iter().filter(|a| a.mode != Mode::Emit) {
            per_target.entry(a.target.key()).or_insert((a.target, Vec::new())).1.push((i, a.mode));
        }
    }
    let mut waw_pairs = Vec::new();
    let mut accumulated = Vec::new();
    for (target, uses) in per_target.values() {
        let label = target.label();
        let mut writers: Vec<usize> = Vec::new(); // last write or the accumulators since it
        let mut writers_accumulate = false;
        let mut readers: Vec<usize> = Vec::new();
        if uses.iter().any(|(_, m)| *m == Mode::Accumulate) {
            accumulated.push(*target);
        }
        for &(i, mode) in uses {
            match mode {
                Mode::Read | Mode::ReadIfPresent => {
                    for &w in &writers {
                        add(&mut edges, w, i, EdgeReason::ReadAfterWrite(label.clone()));
                    }
                    readers.push(i);
                }
                Mode::Write => {
                    for &r in &readers {
                        add(&mut edges, r, i, EdgeReason::WriteAfterRead(label.clone()));
                    }
                    for &w in &writers {
                        if w != i {
                            add(&mut edges, w, i, EdgeReason::WriteAfterWrite(label.clone()));
                            waw_pairs.push((w, i, label.clone()));
                        }
                    }
                    writers = vec![i];
                    writers_accumulate = false;
                    readers.clear();
                }
                Mode::Emit => unreachable!("emits are filtered out above"),
                Mode::Accumulate => {
                    for &r in &readers {
                        add(&mut edges, r, i, EdgeReason::WriteAfterRead(label.clone()));
                    }
                    if writers_accumulate {
                        writers.push(i);
                    } else {
                        for &w in &writers {
                            add(&mut edges, w, i, EdgeReason::WriteAfterWrite(label.clone()));
                        }
                        writers = vec![i];
                        writers_accumulate = true;
                    }
                    readers.clear();
                }
            }
        }
    }
    for (i, n) in nodes.iter().enumerate() {
        for a in &n.after {
            let Some(&j) = names.get(a.as_str()) else {
                return Err(ScheduleError::UnknownAfter {
                    stage: n.name.clone(),
                    missing: a.clone(),
                    known: nodes.iter().map(|m| m.name.as_str()).collect::<Vec<_>>().join(", "),
                });
            };
            add(&mut edges, j, i, EdgeReason::Explicit);
        }
    }
    for (&(a, b), r) in &edges {
        graph.add_edge(idx[a], idx[b], r.clone());
    }

    // Cycles: report the whole strongly connected component with the targets on its edges.
    for scc in tarjan_scc(&graph) {
        if scc.len() > 1 {
            let mut members: Vec<usize> = scc.iter().map(|n| graph[*n]).collect();
            members.sort_unstable();
            let set: BTreeSet<usize> = members.iter().copied().collect();
            let mut ties = BTreeSet::new();
            for (&(a, b), r) in &edges {
                if set.contains(&a) && set.contains(&b) {
                    for reason in r {
                        ties.insert(match reason {
                            EdgeReason::Explicit => {
                                format!("{} after {}", nodes[b].name, nodes[a].name)
                            }
                            EdgeReason::ReadAfterWrite(t)
                            | EdgeReason::WriteAfterRead(t)
                            | EdgeReason::WriteAfterWrite(t) => t.clone(),
                        });
                    }
                }
            }
            let mut stages: Vec<String> = members.iter().map(|&m| nodes[m].name.clone()).collect();
            stages.push(nodes[members[0]].name.clone());
            return Err(ScheduleError::Cycle { stages, ties: ties.into_iter().collect() });
        }
    }

    // Ambiguities: write-after-write pairs that nothing but their own WAW edges orders.
    let mut warnings = Vec::new();
    if ambiguity != Ambiguity::Ignore {
        let mut without_waw: DiGraph<usize, ()> = DiGraph::new();
        let idx2: Vec<NodeIndex> = (0..nodes.len()).map(|i| without_waw.add_node(i)).collect();
        for (&(a, b), r) in &edges {
            if r.iter().any(|x| !matches!(x, EdgeReason::WriteAfterWrite(_))) {
                without_waw.add_edge(idx2[a], idx2[b], ());
            }
        }
        for (a, b, target) in waw_pairs {
            if !has_path_connecting(&without_waw, idx2[a], idx2[b], None) {
                let (first, second) = (nodes[a].name.clone(), nodes[b].name.clone());
                match ambiguity {
                    Ambiguity::Error => return Err(ScheduleError::Ambiguity { first, second, target }),
                    _ => warnings.push(ScheduleWarning(format!(
                        "stages `{first}` and `{second}` both write {target} with no order between them but file order"
                    ))),
                }
            }
        }
    }

    // Topological order, keeping file order among ready stages (Kahn with a min-heap).
    let n = nodes.len();
    let mut indeg = vec![0usize; n];
    let mut succ = vec![Vec::new(); n];
    for &(a, b) in edges.keys() {
        indeg[b] += 1;
        succ[a].push(b);
    }
    let mut ready: std::collections::BinaryHeap<std::cmp::Reverse<usize>> =
        (0..n).filter(|&i| indeg[i] == 0).map(std::cmp::Reverse).collect();
    let mut order = Vec::with_capacity(n);
    let mut waves = vec![0usize; n];
    while let Some(std::cmp::Reverse(i)) = ready.pop() {
        order.push(i);
        for &j in &succ[i] {
            waves[j] = waves[j].max(waves[i] + 1);
            indeg[j] -= 1;
            if indeg[j] == 0 {
                ready.push(std::cmp::Reverse(j));
            }
        }
    }
    debug_assert_eq!(order.len(), n, "cycles were rejected above");
    Ok(Schedule {
        order,
        edges: edges.into_iter().map(|((a, b), r)| (a, b, r)).collect(),
        waves,
        warnings,
        accumulated,
    })
}
