//! The particle store: structure of arrays, one [`PhaseStore`] per [`Phase`].
//!
//! A column exists only when a stage declares the attribute or a scene block initialises it (a dam break has no
//! temperature column). Every particle has a stable id. Emission and deletion requested during a step are queued
//! in [`Changes`] and applied by [`ParticleStore::apply_changes`] at the step boundary to every column at once,
//! stage scratch included, since scratch columns live in the same store.

use std::sync::Arc;

use glam::Vec3A;
use thiserror::Error;

use crate::access::{AccessGuard, GuardSlot, Undeclared};
use crate::attr::{AttrDef, AttrKind};
use crate::column::Column;
use crate::phase::Phase;

/// Errors of column access: a stage asked for a column that is not there, or with another element type.
#[derive(Debug, Error, PartialEq)]
pub enum StoreError {
    #[error("{phase} has no attribute `{attr}` (present: {present})")]
    Missing { phase: Phase, attr: String, present: String },
    #[error("{phase}.{attr} is {actual}, not {wanted}")]
    WrongKind { phase: Phase, attr: String, actual: &'static str, wanted: &'static str },
    #[error("{phase}.{attr} is already registered as {existing} [{existing_unit}], not {new} [{new_unit}]")]
    Conflict {
        phase: Phase,
        attr: String,
        existing: &'static str,
        existing_unit: &'static str,
        new: &'static str,
        new_unit: &'static str,
    },
    #[error("the same column {phase}.{attr} was requested twice in one borrow")]
    Aliased { phase: Phase, attr: String },
    #[error("{0}")]
    Undeclared(Undeclared),
}

/// The columns of one phase.
#[derive(Clone, Debug)]
pub struct PhaseStore {
    phase: Phase,
    ids: Vec<u32>,
    next_id: u32,
    defs: Vec<AttrDef>,
    cols: Vec<Column>,
    /// The running stage's declared accesses, checked on every column lookup (see [`crate::access`]).
    guard: GuardSlot,
}

macro_rules! typed_access {
    ($get:ident, $get_mut:ident, $as:ident, $as_mut:ident, $t:ty, $kind:expr) => {
        pub fn $get(&self, attr: &str) -> Result<&[$t], StoreError> {
            let i = self.index_of(attr, false)?;
            self.cols[i].$as().ok_or_else(|| self.wrong_kind(i, $kind))
        }
        pub fn $get_mut(&mut self, attr: &str) -> Result<&mut [$t], StoreError> {
            let i = self.index_of(attr, true)?;
            if self.cols[i].kind() != $kind {
                return Err(self.wrong_kind(i, $kind));
            }
            Ok(self.cols[i].$as_mut().expect("kind checked"))
        }
    };
}

impl PhaseStore {
    pub fn new(phase: Phase) -> Self {
        PhaseStore { phase, ids: Vec::new(), next_id: 0, defs: Vec::new(), cols: Vec::new(), guard: GuardSlot(None) }
    }

    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// Number of particles.
    pub fn len(&self) -> usize {
        self.ids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    /// Stable particle ids, one per row.
    pub fn ids(&self) -> &[u32] {
        &self.ids
    }

    /// The id the next inserted particle gets.
    pub fn next_id(&self) -> u32 {
        self.next_id
    }

    /// Definitions of the present attributes, in registration order (the registry of this phase).
    pub fn defs(&self) -> &[AttrDef] {
        &self.defs
    }

    /// Every column with its definition.
    pub fn columns(&self) -> impl Iterator<Item = (&AttrDef, &Column)> {
        self.defs.iter().zip(&self.cols)
    }

    pub fn has(&self, attr: &str) -> bool {
        self.defs.iter().any(|d| d.name == attr)
    }

    pub fn def(&self, attr: &str) -> Option<&AttrDef> {
        self.defs.iter().find(|d| d.name == attr)
    }

    /// The row of `attr` in the registry, after checking the lookup against the running stage's declarations
    /// (`write`: a mutable borrow).
    fn index_of(&self, attr: &str, write: bool) -> Result<usize, StoreError> {
        self.guard.check_attr(self.phase, attr, write).map_err(StoreError::Undeclared)?;
        self.defs.iter().position(|d| d.name == attr).ok_or_else(|| StoreError::Missing {
            phase: self.phase,
            attr: attr.to_string(),
            present: self.defs.iter().map(|d| d.name).collect::<Vec<_>>().join(", "),
        })
    }

    fn wrong_kind(&self, i: usize, wanted: AttrKind) -> StoreError {
        StoreError::WrongKind {
            phase: self.phase,
            attr: self.defs[i].name.to_string(),
            actual: self.defs[i].kind.name(),
            wanted: wanted.name(),
        }
    }

    /// Allocates the column of `def` with default values if it is not present yet. Registering the same name
    /// with another type or unit is an error (two stages disagree on what the attribute is).
    pub fn ensure(&mut self, def: &AttrDef) -> Result<(), StoreError> {
        if let Some(existing) = self.def(def.name) {
            if existing.kind != def.kind || existing.unit != def.unit {
                return Err(StoreError::Conflict {
                    phase: self.phase,
                    attr: def.name.to_string(),
                    existing: existing.kind.name(),
                    existing_unit: existing.unit,
                    new: def.kind.name(),
                    new_unit: def.unit,
                });
            }
            return Ok(());
        }
        self.defs.push(*def);
        self.cols.push(Column::new(def, self.len()));
        Ok(())
    }

    pub fn column(&self, attr: &str) -> Result<&Column, StoreError> {
        Ok(&self.cols[self.index_of(attr, false)?])
    }

    pub fn column_mut(&mut self, attr: &str) -> Result<&mut Column, StoreError> {
        let i = self.index_of(attr, true)?;
        Ok(&mut self.cols[i])
    }

    /// Several distinct columns mutably at once: `let [x, v] = lava.columns_mut(["position", "velocity"])?;`.
    pub fn columns_mut<const N: usize>(&mut self, attrs: [&str; N]) -> Result<[&mut Column; N], StoreError> {
        let mut idx = [0usize; N];
        for (k, a) in attrs.iter().enumerate() {
            idx[k] = self.index_of(a, true)?;
        }
        let phase = self.phase;
        self.cols.get_disjoint_mut(idx).map_err(|_| StoreError::Aliased { phase, attr: attrs.join(", ") })
    }

    /// Columns to read and columns to write at once, as the stage declared them:
    /// `let ([a], [x, v]) = lava.columns_split(["acceleration"], ["position", "velocity"])?;`. The written ones
    /// must be distinct from each other and from the read ones.
    pub fn columns_split<const R: usize, const W: usize>(
        &mut self,
        reads: [&str; R],
        writes: [&str; W],
    ) -> Result<([&Column; R], [&mut Column; W]), StoreError> {
        let mut ridx = [0usize; R];
        for (k, a) in reads.iter().enumerate() {
            ridx[k] = self.index_of(a, false)?;
        }
        let mut widx = [0usize; W];
        for (k, a) in writes.iter().enumerate() {
            widx[k] = self.index_of(a, true)?;
        }
        let aliased = (0..W).any(|k| widx[..k].contains(&widx[k]) || ridx.contains(&widx[k]));
        if aliased {
            return Err(StoreError::Aliased { phase: self.phase, attr: [&reads[..], &writes[..]].concat().join(", ") });
        }
        let mut r: [Option<&Column>; R] = [None; R];
        let mut w: [Option<&mut Column>; W] = std::array::from_fn(|_| None);
        for (i, c) in self.cols.iter_mut().enumerate() {
            if let Some(k) = widx.iter().position(|&x| x == i) {
                w[k] = Some(c);
            } else if ridx.contains(&i) {
                let c: &Column = c;
                for (slot, _) in r.iter_mut().zip(&ridx).filter(|(_, x)| **x == i) {
                    *slot = Some(c);
                }
            }
        }
        Ok((r.map(|c| c.expect("every read index was found")), w.map(|c| c.expect("every write index was found"))))
    }

    typed_access!(f32, f32_mut, as_f32, as_f32_mut, f32, AttrKind::F32);
    typed_access!(vec3, vec3_mut, as_vec3, as_vec3_mut, Vec3A, AttrKind::Vec3);
    typed_access!(u32, u32_mut, as_u32, as_u32_mut, u32, AttrKind::U32);
    typed_access!(u8, u8_mut, as_u8, as_u8_mut, u8, AttrKind::U8);

    /// Appends `n` particles with default values and fresh ids; returns the index range of the new rows.
    pub fn push_default(&mut self, n: usize) -> std::ops::Range<usize> {
        let start = self.len();
        for (d, c) in self.defs.iter().zip(&mut self.cols) {
            c.extend_default(d, n);
        }
        let first = self.next_id;
        self.ids.extend(first..first + n as u32);
        self.next_id += n as u32;
        start..start + n
    }

    /// Appends the rows of `staged` (which has a subset of this phase's columns, each of the same kind). Columns
    /// absent from `staged` get default values. New rows get fresh ids; the ids of `staged` are ignored.
    pub fn append(&mut self, staged: &PhaseStore) -> Result<(), StoreError> {
        let n = staged.len();
        if n == 0 {
            return Ok(());
        }
        for d in &staged.defs {
            self.ensure(d)?;
        }
        for (d, c) in self.defs.iter().zip(&mut self.cols) {
            match staged.defs.iter().position(|s| s.name == d.name) {
                Some(j) => c.append(&staged.cols[j]),
                None => c.extend_default(d, n),
            }
        }
        let first = self.next_id;
        self.ids.extend(first..first + n as u32);
        self.next_id += n as u32;
        Ok(())
    }

    /// Removes the rows whose `keep` flag is false from every column, keeping the order of the others.
    pub fn retain_mask(&mut self, keep: &[bool]) {
        assert_eq!(keep.len(), self.len(), "mask length must equal the particle count");
        for c in &mut self.cols {
            c.retain_mask(keep);
        }
        let mut i = 0;
        self.ids.retain(|_| {
            let k = keep[i];
            i += 1;
            k
        });
    }

    /// Reorders every column: new row `i` is old row `perm[i]`. Ids travel with their data.
    pub fn permute(&mut self, perm: &[u32]) {
        assert_eq!(perm.len(), self.len(), "permutation length must equal the particle count");
        for c in &mut self.cols {
            c.permute(perm);
        }
        let old = std::mem::take(&mut self.ids);
        self.ids = perm.iter().map(|&p| old[p as usize]).collect();
    }

    /// Reorders by a key per particle (e.g. its spatial cell index), stable for equal keys.
    pub fn sort_by_key<K: Ord + Copy>(&mut self, keys: &[K]) {
        let mut perm: Vec<u32> = (0..self.len() as u32).collect();
        perm.sort_by_key(|&i| keys[i as usize]);
        self.permute(&perm);
    }

    /// Row index of particle `id` (linear scan; for diagnostics and tests, not for inner loops).
    pub fn index_of_id(&self, id: u32) -> Option<usize> {
        self.ids.iter().position(|&x| x == id)
    }

    /// An empty store with the same column definitions, for staging emitted particles.
    pub fn empty_like(&self) -> PhaseStore {
        PhaseStore {
            phase: self.phase,
            ids: Vec::new(),
            next_id: 0,
            defs: self.defs.clone(),
            cols: self.defs.iter().map(|d| Column::empty(d.kind)).collect(),
            guard: GuardSlot(None),
        }
    }

    /// Restores ids and the id counter (used when loading a checkpoint).
    pub fn set_ids(&mut self, ids: Vec<u32>, next_id: u32) {
        assert_eq!(ids.len(), self.len());
        self.ids = ids;
        self.next_id = next_id;
    }

    /// Replaces the particles by saved ones (a checkpoint): `columns` must hold every checkpointed attribute of
    /// this phase, with the length of `ids`; attributes that are not checkpointed (scratch) get their defaults.
    /// Saved attributes this store does not have are an error too: the checkpoint belongs to another pipeline.
    pub fn restore(&mut self, ids: Vec<u32>, next_id: u32, columns: Vec<(String, Column)>) -> Result<(), RestoreError> {
        let n = ids.len();
        let mut cols: Vec<Column> = self.defs.iter().map(|d| Column::new(d, n)).collect();
        let mut seen = vec![false; self.defs.len()];
        for (name, col) in columns {
            let i = self
                .defs
                .iter()
                .position(|d| d.name == name)
                .ok_or_else(|| RestoreError::Unknown { phase: self.phase, attr: name.clone() })?;
            let def = &self.defs[i];
            if col.kind() != def.kind || col.len() != n {
                return Err(RestoreError::Shape {
                    phase: self.phase,
                    attr: name,
                    detail: format!(
                        "{} values of {}, expected {n} of {}",
                        col.len(),
                        col.kind().name(),
                        def.kind.name()
                    ),
                });
            }
            cols[i] = col;
            seen[i] = true;
        }
        if let Some(d) = self.defs.iter().zip(&seen).find(|(d, s)| d.checkpoint && !**s).map(|(d, _)| d) {
            return Err(RestoreError::Missing { phase: self.phase, attr: d.name.to_string() });
        }
        self.ids = ids;
        self.next_id = next_id;
        self.cols = cols;
        Ok(())
    }

    /// Feeds ids, the id counter and every checkpointed column (in registration order) into `f` as bytes:
    /// exactly what a checkpoint saves, for state hashes.
    pub fn visit_state(&self, mut f: impl FnMut(&str, &[u8])) {
        let mut buf = Vec::new();
        Column::write_u32s_le(&self.ids, &mut buf);
        buf.extend_from_slice(&self.next_id.to_le_bytes());
        f("ids", &buf);
        for (d, c) in self.columns().filter(|(d, _)| d.checkpoint) {
            buf.clear();
            c.write_le(&mut buf);
            f(d.name, &buf);
        }
    }
}

/// Why saved particles do not fit a store.
#[derive(Debug, Error, PartialEq)]
pub enum RestoreError {
    #[error("the checkpoint has {phase}.{attr}, which this pipeline does not use")]
    Unknown { phase: Phase, attr: String },
    #[error("the checkpoint lacks {phase}.{attr}, which this pipeline needs")]
    Missing { phase: Phase, attr: String },
    #[error("{phase}.{attr} in the checkpoint has {detail}")]
    Shape { phase: Phase, attr: String, detail: String },
}

/// Emission and deletion requested during a step, applied at the step boundary.
#[derive(Debug, Default)]
pub struct Changes {
    staged: [Option<PhaseStore>; 3],
    removed: [Vec<u32>; 3],
}

impl Changes {
    /// Marks row `index` of `phase` for deletion at the end of the step. Marking twice is harmless.
    pub fn remove(&mut self, phase: Phase, index: usize) {
        self.removed[phase.index()].push(index as u32);
    }

    /// The number of rows of `phase` marked for deletion so far (duplicates included).
    pub fn removed_count(&self, phase: Phase) -> usize {
        self.removed[phase.index()].len()
    }

    pub fn is_empty(&self) -> bool {
        self.removed.iter().all(Vec::is_empty) && self.staged.iter().flatten().all(PhaseStore::is_empty)
    }
}

/// All particles of a scene.
#[derive(Clone, Debug)]
pub struct ParticleStore {
    phases: [PhaseStore; 3],
}

impl Default for ParticleStore {
    fn default() -> Self {
        Self::new()
    }
}

impl ParticleStore {
    pub fn new() -> Self {
        ParticleStore { phases: Phase::ALL.map(PhaseStore::new) }
    }

    pub fn phase(&self, phase: Phase) -> &PhaseStore {
        &self.phases[phase.index()]
    }

    pub fn phase_mut(&mut self, phase: Phase) -> &mut PhaseStore {
        &mut self.phases[phase.index()]
    }

    /// All three phases mutably at once (lava, boundary, smoke), for stages that read one and write another.
    pub fn phases_mut(&mut self) -> [&mut PhaseStore; 3] {
        let [a, b, c] = &mut self.phases;
        [a, b, c]
    }

    pub fn phases(&self) -> impl Iterator<Item = &PhaseStore> {
        self.phases.iter()
    }

    /// Total number of particles.
    pub fn len(&self) -> usize {
        self.phases.iter().map(PhaseStore::len).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Arms (`Some`) or disarms (`None`) the access check of every phase: while armed, every column lookup is
    /// checked against the guard's declarations ([`crate::access`]). The pipeline arms it around each stage.
    pub fn set_guard(&mut self, guard: Option<&Arc<AccessGuard>>) {
        for p in &mut self.phases {
            p.guard = GuardSlot(guard.cloned());
        }
    }

    /// Staging rows for particles to emit into `phase`, with the phase's columns. Push with
    /// [`PhaseStore::push_default`] and fill the columns; they join the store at the step boundary.
    pub fn staging<'a>(&self, changes: &'a mut Changes, phase: Phase) -> &'a mut PhaseStore {
        changes.staged[phase.index()].get_or_insert_with(|| self.phase(phase).empty_like())
    }

    /// Applies queued deletions, then appends queued emissions, to every column of every phase.
    /// Returns (removed, inserted) particle counts.
    pub fn apply_changes(&mut self, changes: &mut Changes) -> Result<(usize, usize), StoreError> {
        let (mut removed, mut inserted) = (0, 0);
        for phase in Phase::ALL {
            let p = &mut self.phases[phase.index()];
            let marks = &mut changes.removed[phase.index()];
            if !marks.is_empty() {
                let mut keep = vec![true; p.len()];
                for &i in marks.iter() {
                    if let Some(k) = keep.get_mut(i as usize) {
                        removed += usize::from(*k);
                        *k = false;
                    }
                }
                p.retain_mask(&keep);
                marks.clear();
            }
            if let Some(staged) = changes.staged[phase.index()].as_mut() {
                inserted += staged.len();
                p.append(staged)?;
                *staged = p.empty_like();
            }
        }
        Ok((removed, inserted))
    }
}
