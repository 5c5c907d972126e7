//! Property tests of the particle store: random sequences of insert (direct and staged), remove and reorder keep
//! every column as long as the id column, and every id with its own data.

use glam::Vec3A;
use proptest::prelude::*;
use volcano_core::attr::{AttrDef, AttrKind, attrs};
use volcano_core::{Changes, ParticleStore, Phase};

const TAG: AttrDef = AttrDef::state("tag", AttrKind::U32, "1", "copy of the id, to check ids keep their data");
const SCRATCH: AttrDef = AttrDef::scratch("scratch", AttrKind::F32, "1", "stage scratch, must follow its row");

#[derive(Debug, Clone)]
enum Op {
    Push(usize),
    Stage(usize),
    Remove(Vec<usize>),
    Reorder(u64),
}

fn op() -> impl Strategy<Value = Op> {
    prop_oneof![
        (0usize..20).prop_map(Op::Push),
        (0usize..20).prop_map(Op::Stage),
        proptest::collection::vec(0usize..64, 0..12).prop_map(Op::Remove),
        any::<u64>().prop_map(Op::Reorder),
    ]
}

/// Writes the data every particle must carry: position.x = id, tag = id, scratch = 2 id.
fn stamp(p: &mut volcano_core::PhaseStore, range: std::ops::Range<usize>) {
    let ids: Vec<u32> = p.ids()[range.clone()].to_vec();
    for (k, i) in range.enumerate() {
        p.vec3_mut("position").expect("position")[i] = Vec3A::new(ids[k] as f32, 0.0, 0.0);
        p.u32_mut("tag").expect("tag")[i] = ids[k];
        p.f32_mut("scratch").expect("scratch")[i] = 2.0 * ids[k] as f32;
    }
}

fn check(store: &ParticleStore, phase: Phase) -> Result<(), TestCaseError> {
    let p = store.phase(phase);
    for (_, c) in p.columns() {
        prop_assert_eq!(c.len(), p.len());
    }
    let x = p.vec3("position").expect("position");
    let tag = p.u32("tag").expect("tag");
    let s = p.f32("scratch").expect("scratch");
    let mut seen = std::collections::BTreeSet::new();
    for (i, &id) in p.ids().iter().enumerate() {
        prop_assert!(seen.insert(id), "duplicate id {}", id);
        prop_assert_eq!(tag[i], id);
        prop_assert_eq!(x[i].x, id as f32);
        prop_assert_eq!(s[i], 2.0 * id as f32);
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]
    #[test]
    fn insert_remove_reorder_keep_ids_with_their_data(ops in proptest::collection::vec(op(), 1..40)) {
        let mut store = ParticleStore::new();
        let phase = Phase::Smoke;
        for d in [attrs::POSITION, TAG, SCRATCH] {
            store.phase_mut(phase).ensure(&d).expect("ensure");
        }
        let mut changes = Changes::default();
        let mut model: std::collections::BTreeSet<u32> = Default::default();
        for op in ops {
            match op {
                Op::Push(n) => {
                    let p = store.phase_mut(phase);
                    let r = p.push_default(n);
                    model.extend(p.ids()[r.clone()].iter().copied());
                    stamp(p, r);
                }
                Op::Stage(n) => {
                    // Emission: staged rows join at the step boundary with fresh ids, so stamp after applying.
                    let next = store.phase(phase).next_id();
                    store.staging(&mut changes, phase).push_default(n);
                    let (_, inserted) = store.apply_changes(&mut changes).expect("apply");
                    prop_assert_eq!(inserted, n);
                    let p = store.phase_mut(phase);
                    let len = p.len();
                    stamp(p, len - n..len);
                    model.extend(next..next + n as u32);
                }
                Op::Remove(rows) => {
                    let len = store.phase(phase).len();
                    let mut expect_removed = std::collections::BTreeSet::new();
                    for r in rows {
                        if len > 0 {
                            let i = r % len;
                            changes.remove(phase, i);
                            expect_removed.insert(store.phase(phase).ids()[i]);
                        }
                    }
                    let (removed, _) = store.apply_changes(&mut changes).expect("apply");
                    prop_assert_eq!(removed, expect_removed.len());
                    for id in expect_removed {
                        model.remove(&id);
                    }
                }
                Op::Reorder(seed) => {
                    let p = store.phase_mut(phase);
                    let keys: Vec<u32> = p.ids().iter().map(|&id| (u64::from(id).wrapping_mul(seed | 1) >> 7) as u32).collect();
                    p.sort_by_key(&keys);
                }
            }
            check(&store, phase)?;
            let ids: std::collections::BTreeSet<u32> = store.phase(phase).ids().iter().copied().collect();
            prop_assert_eq!(&ids, &model);
        }
    }
}

#[test]
fn a_column_registered_twice_with_another_unit_is_a_conflict() {
    let mut store = ParticleStore::new();
    let p = store.phase_mut(Phase::Lava);
    p.ensure(&attrs::TEMPERATURE).expect("first");
    let celsius = AttrDef::state("temperature", AttrKind::F32, "degC", "wrong unit");
    assert!(matches!(p.ensure(&celsius), Err(volcano_core::StoreError::Conflict { .. })));
}

#[test]
fn columns_mut_rejects_aliasing_and_missing_columns() {
    let mut store = ParticleStore::new();
    let p = store.phase_mut(Phase::Lava);
    p.ensure(&attrs::POSITION).expect("ensure");
    assert!(matches!(p.columns_mut(["position", "position"]), Err(volcano_core::StoreError::Aliased { .. })));
    assert!(matches!(p.columns_mut(["position", "velocity"]), Err(volcano_core::StoreError::Missing { .. })));
    assert!(matches!(p.f32("position"), Err(volcano_core::StoreError::WrongKind { .. })));
}

#[test]
fn a_column_added_later_covers_existing_particles_with_its_default() {
    let mut store = ParticleStore::new();
    let p = store.phase_mut(Phase::Lava);
    p.ensure(&attrs::POSITION).expect("ensure");
    p.push_default(5);
    p.ensure(&attrs::TEMPERATURE.with_default(300.0)).expect("ensure");
    assert_eq!(p.f32("temperature").expect("t"), &[300.0; 5]);
}

proptest! {
    /// Column bytes round-trip bit for bit (NaN payloads and signed zeros included), for every kind.
    #[test]
    fn column_bytes_round_trip(bits in proptest::collection::vec(any::<u32>(), 0..60)) {
        use volcano_core::Column;
        let f: Vec<f32> = bits.iter().map(|b| f32::from_bits(*b)).collect();
        let v: Vec<Vec3A> = f.chunks_exact(3).map(|c| Vec3A::new(c[0], c[1], c[2])).collect();
        let bytes: Vec<u8> = bits.iter().map(|b| *b as u8).collect();
        for col in [Column::F32(f.clone()), Column::Vec3(v), Column::U32(bits.clone()), Column::U8(bytes)] {
            let mut buf = Vec::new();
            col.write_le(&mut buf);
            let back = Column::read_le(col.kind(), &buf).expect("fits");
            let (mut a, mut b) = (Vec::new(), Vec::new());
            col.write_le(&mut a);
            back.write_le(&mut b);
            prop_assert_eq!(a, b);
            prop_assert_eq!(back.len(), col.len());
        }
    }
}

/// Restoring saved particles: scratch columns come back as defaults, a missing checkpointed column or one of the
/// wrong length is refused.
#[test]
fn restore_checks_the_saved_columns() {
    use volcano_core::{Column, RestoreError};
    let mut p = volcano_core::PhaseStore::new(Phase::Lava);
    p.ensure(&attrs::POSITION).expect("position");
    p.ensure(&SCRATCH).expect("scratch");
    p.push_default(3);
    let pos = Column::Vec3(vec![Vec3A::ONE; 2]);
    p.restore(vec![7, 9], 10, vec![("position".into(), pos.clone())]).expect("restore");
    assert_eq!(p.ids(), &[7, 9]);
    assert_eq!(p.next_id(), 10);
    assert_eq!(p.f32("scratch").expect("scratch"), &[0.0, 0.0]);
    assert_eq!(
        p.restore(vec![1], 2, vec![]),
        Err(RestoreError::Missing { phase: Phase::Lava, attr: "position".into() })
    );
    assert!(matches!(p.restore(vec![1], 2, vec![("position".into(), pos.clone())]), Err(RestoreError::Shape { .. })));
    assert!(matches!(
        p.restore(vec![7, 9], 10, vec![("position".into(), pos), ("temperature".into(), Column::F32(vec![0.0; 2]))]),
        Err(RestoreError::Unknown { .. })
    ));
}
