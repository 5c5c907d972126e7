//! Neighbour lists against brute force on random sets, including particles exactly on cell borders and on the
//! domain edge, within one set and across two sets.

use glam::Vec3A;
use proptest::prelude::*;
use volcano_core::neighbors::{Grid, NeighborList};
use volcano_core::scene::Aabb;

fn brute(q: &[Vec3A], g: &[Vec3A], r: f32, same: bool) -> Vec<Vec<u32>> {
    q.iter()
        .enumerate()
        .map(|(i, p)| {
            (0..g.len() as u32)
                .filter(|&j| !(same && j as usize == i) && (*p - g[j as usize]).length_squared() < r * r)
                .collect()
        })
        .collect()
}

/// Points on a lattice of step h/2 (so many lie exactly on cell borders) plus random ones, in [0, 1]^3.
fn points() -> impl Strategy<Value = Vec<Vec3A>> {
    let lattice = (0u32..=8, 0u32..=8, 0u32..=8).prop_map(|(a, b, c)| Vec3A::new(a as f32, b as f32, c as f32) * 0.125);
    let free = (0.0f32..=1.0, 0.0f32..=1.0, 0.0f32..=1.0).prop_map(|(a, b, c)| Vec3A::new(a, b, c));
    proptest::collection::vec(prop_oneof![lattice, free], 0..300)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]
    #[test]
    fn lists_equal_brute_force(a in points(), b in points(), r in prop_oneof![Just(0.25f32), 0.05f32..0.5]) {
        let domain = Aabb { min: Vec3A::ZERO, max: Vec3A::ONE };
        let ga = Grid::build(&a, None, &domain, r).expect("grid a");
        let la = NeighborList::build(&a, None, &ga, r, true);
        let expect = brute(&a, &a, r, true);
        for (i, e) in expect.iter().enumerate() {
            let mut got = la.of(i).to_vec();
            got.sort_unstable();
            prop_assert_eq!(&got, e, "row {} of the same set", i);
        }
        // Across sets: queries from b against the grid of a.
        let lb = NeighborList::build(&b, None, &ga, r, false);
        let expect = brute(&b, &a, r, false);
        for (i, e) in expect.iter().enumerate() {
            let mut got = lb.of(i).to_vec();
            got.sort_unstable();
            prop_assert_eq!(&got, e, "row {} across sets", i);
        }
    }
}

#[test]
fn building_twice_gives_identical_lists() {
    let pts: Vec<Vec3A> = (0..5000)
        .map(|i| {
            let f = i as f32;
            Vec3A::new((f * 0.618_034).fract(), (f * 0.414_213).fract(), (f * 0.732_05).fract())
        })
        .collect();
    let domain = Aabb { min: Vec3A::ZERO, max: Vec3A::ONE };
    let g = Grid::build(&pts, None, &domain, 0.05).expect("grid");
    let a = NeighborList::build(&pts, None, &g, 0.05, true);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().expect("pool");
    let b = pool.install(|| NeighborList::build(&pts, None, &g, 0.05, true));
    assert_eq!(a, b, "the same lists on 1 thread and on the default pool");
    assert!(a.pairs() > 5000);
}

/// The near mask only skips queries that have no neighbours: lists with and without it are identical.
#[test]
fn the_near_mask_changes_no_list() {
    let wall: Vec<Vec3A> =
        (0..40).flat_map(|i| (0..40).map(move |j| Vec3A::new(i as f32 * 0.025, 0.0, j as f32 * 0.025))).collect();
    let queries: Vec<Vec3A> = (0..2000)
        .map(|i| {
            let f = i as f32;
            Vec3A::new((f * 0.618_034).fract(), (f * 0.414_213).fract(), (f * 0.732_05).fract())
        })
        .collect();
    let domain = Aabb { min: Vec3A::splat(-0.1), max: Vec3A::splat(1.1) };
    let plain = Grid::build(&wall, None, &domain, 0.05).expect("grid");
    let mut masked = plain.clone();
    masked.compute_near_mask(0.05);
    let a = NeighborList::build(&queries, None, &plain, 0.05, false);
    let b = NeighborList::build(&queries, None, &masked, 0.05, false);
    assert_eq!(a, b);
    assert!(a.pairs() > 100, "some queries are near the wall");
}
