//! Marching cubes with eq 12 temperatures (volcano_stages::surface::marching_cubes): a particle sphere gives a closed,
//! manifold, outward-oriented mesh with the particles' volume and about the sphere's area; temperatures follow
//! a gradient.

use std::collections::HashMap;

use glam::{Vec3, Vec3A};
use volcano_core::Mesh;
use volcano_stages::surface::marching_cubes::{SurfaceInput, SurfaceParams, reconstruct};

/// Lattice points of spacing `s` inside a sphere of radius `radius` around `c`.
fn sphere(c: Vec3A, radius: f32, s: f32) -> Vec<Vec3A> {
    let n = (radius / s).ceil() as i32 + 1;
    let mut v = Vec::new();
    for i in -n..=n {
        for j in -n..=n {
            for k in -n..=n {
                let p = Vec3A::new(i as f32, j as f32, k as f32) * s;
                if p.length() <= radius {
                    v.push(c + p);
                }
            }
        }
    }
    v
}

/// Every undirected edge has two triangles, and they traverse it in opposite directions (a closed, consistently
/// oriented 2-manifold at the edges); every vertex's triangles form one fan (manifold at the vertices). Returns
/// the Euler characteristic V - E + F.
fn check_closed_manifold(m: &Mesh) -> i64 {
    let mut directed: HashMap<(u32, u32), u32> = HashMap::new();
    for t in &m.triangles {
        for k in 0..3 {
            *directed.entry((t[k], t[(k + 1) % 3])).or_default() += 1;
        }
    }
    for (&(a, b), &n) in &directed {
        assert_eq!(n, 1, "directed edge {a}->{b} used {n} times (inconsistent orientation or non-manifold edge)");
        assert!(directed.contains_key(&(b, a)), "edge {a}->{b} has no twin: the mesh has a hole");
    }
    // Vertex fans: following the triangles around a vertex through their shared edges visits all of them.
    let mut around: HashMap<u32, Vec<(u32, u32)>> = HashMap::new();
    for t in &m.triangles {
        for k in 0..3 {
            around.entry(t[k]).or_default().push((t[(k + 1) % 3], t[(k + 2) % 3]));
        }
    }
    for (v, fan) in &around {
        let next: HashMap<u32, u32> = fan.iter().copied().collect();
        let mut at = fan[0].0;
        let mut steps = 0;
        loop {
            at = next[&at];
            steps += 1;
            if at == fan[0].0 || steps > fan.len() {
                break;
            }
        }
        assert_eq!(steps, fan.len(), "vertex {v}: its {} triangles form more than one fan", fan.len());
    }
    let edges = directed.len() as i64 / 2;
    m.positions.len() as i64 - edges + m.triangles.len() as i64
}

fn volume_area(m: &Mesh) -> (f64, f64) {
    let mut vol = 0.0f64;
    let mut area = 0.0f64;
    for t in &m.triangles {
        let [a, b, c] = t.map(|i| m.positions[i as usize].as_dvec3());
        vol += a.dot(b.cross(c)) / 6.0;
        area += 0.5 * (b - a).cross(c - a).length();
    }
    (vol, area)
}

#[test]
fn sphere_mesh_is_closed_manifold_with_the_particle_volume() {
    let s = 0.05f32;
    // Off the grid's alignment on purpose.
    let x = sphere(Vec3A::new(0.013, -0.021, 0.007), 10.0 * s, s);
    let params = SurfaceParams::with_radius(0.5 * s);
    let m = reconstruct(&SurfaceInput { positions: &x, temperature_k: None, solid: None }, &params).expect("extent");
    assert!(m.triangles.len() > 1000);
    let euler = check_closed_manifold(&m);
    assert_eq!(euler, 2, "one closed surface of genus 0");
    let (vol, area) = volume_area(&m);
    let v_particles = x.len() as f64 * f64::from(s).powi(3);
    let r_eq = (3.0 * v_particles / (4.0 * std::f64::consts::PI)).cbrt();
    let a_sphere = 4.0 * std::f64::consts::PI * r_eq * r_eq;
    eprintln!(
        "N {} tris {} vol {vol} / {v_particles} = {:.4}, area {area} / {a_sphere} = {:.4}",
        x.len(),
        m.triangles.len(),
        vol / v_particles,
        area / a_sphere
    );
    // Outward normals: the signed volume is positive and each vertex normal points away from the centre.
    assert!(vol > 0.0);
    let c = Vec3::new(0.013, -0.021, 0.007);
    let outward = m.positions.iter().zip(&m.normals).filter(|(p, n)| (**p - c).dot(**n) > 0.0).count();
    assert_eq!(outward, m.positions.len());
    assert!((vol / v_particles - 1.0).abs() < 0.02, "volume {vol} m^3 against {v_particles} m^3 of particles");
    assert!((area / a_sphere - 1.0).abs() < 0.06, "area {area} m^2 against {a_sphere} m^2 of the sphere");
}

#[test]
fn sphere_topology_holds_wherever_it_sits_on_the_grid() {
    let s = 0.05f32;
    for (k, c) in
        [Vec3A::ZERO, Vec3A::new(0.0125, 0.0125, 0.0125), Vec3A::new(-0.0031, 0.0177, 0.0402)].iter().enumerate()
    {
        let x = sphere(*c, 6.5 * s, s);
        let params = SurfaceParams::with_radius(0.5 * s);
        let m =
            reconstruct(&SurfaceInput { positions: &x, temperature_k: None, solid: None }, &params).expect("extent");
        assert_eq!(check_closed_manifold(&m), 2, "offset {k}");
        let (vol, _) = volume_area(&m);
        let v_particles = x.len() as f64 * f64::from(s).powi(3);
        eprintln!("offset {k}: N {} vol ratio {:.4}", x.len(), vol / v_particles);
        assert!((vol / v_particles - 1.0).abs() < 0.02, "offset {k}: volume {vol} against {v_particles}");
    }
}

/// A block with T linear in x: eq 12 reproduces a linear field wherever the particles around a vertex are
/// symmetric in x, so on the faces parallel to x the vertex temperature equals T(x) at the vertex; on the
/// faces across x the average is taken over particles on one side, biased inwards by under one spacing.
#[test]
fn vertex_temperatures_follow_a_gradient() {
    let s = 0.05f32;
    let n = 12;
    let grad = 500.0f32; // K/m
    let mut x = Vec::new();
    for i in 0..n {
        for j in 0..n {
            for k in 0..n {
                x.push(Vec3A::new(i as f32, j as f32, k as f32) * s);
            }
        }
    }
    let t: Vec<f32> = x.iter().map(|p| 1000.0 + grad * p.x).collect();
    // The half with x above the middle is solid.
    let solid: Vec<bool> = x.iter().map(|p| p.x > 0.5 * (n - 1) as f32 * s).collect();
    let params = SurfaceParams::with_radius(0.5 * s);
    let m = reconstruct(&SurfaceInput { positions: &x, temperature_k: Some(&t), solid: Some(&solid) }, &params)
        .expect("extent");
    assert_eq!(check_closed_manifold(&m), 2);
    let (mut worst_side, mut worst_end) = (0.0f32, 0.0f32);
    for (v, p) in m.positions.iter().enumerate() {
        let err = (m.temperature_k[v] - (1000.0 + grad * p.x)).abs();
        // Clear of the x faces by a kernel support: a symmetric neighbourhood in x.
        if p.x > 2.0 * s && p.x < (n as f32 - 3.0) * s {
            worst_side = worst_side.max(err);
        } else {
            worst_end = worst_end.max(err);
        }
    }
    eprintln!("worst side {worst_side} K, worst end {worst_end} K (grad * s = {} K)", grad * s);
    assert!(worst_side < 0.01 * grad * s, "side faces: {worst_side} K");
    assert!(worst_end < grad * s, "end faces: {worst_end} K");
    // Fluid and solid surfaces are told apart at the middle.
    let mid = 0.5 * (n - 1) as f32 * s;
    for (ti, tri) in m.triangles.iter().enumerate() {
        let cx = tri.iter().map(|&v| m.positions[v as usize].x).sum::<f32>() / 3.0;
        if (cx - mid).abs() > 2.0 * s {
            assert_eq!(m.triangle_is_solid(ti), cx > mid, "triangle at x = {cx}");
        }
    }
    // A face's temperature is its vertices' mean, so on the linear field it is the field at the centroid to
    // within the worst vertex's error.
    // Faces whose vertices all lie on the side faces (centroid clear of the ends by another spacing) keep the
    // side faces' 0.15 K.
    for ti in 0..m.triangles.len() {
        let tt = m.triangle_temperature_k(ti).expect("temperature");
        let cx = m.triangles[ti].iter().map(|&v| m.positions[v as usize].x).sum::<f32>() / 3.0;
        let field = 1000.0 + grad * cx;
        let side = cx > 3.0 * s && cx < (n as f32 - 4.0) * s;
        let bound = if side { worst_side } else { worst_side.max(worst_end) } + 1e-3;
        assert!((tt - field).abs() <= bound, "triangle {ti}: {tt} K against {field} K at its centroid");
    }
}

/// A cube of fluid with a bubble inside: the blocks deep in the fluid are told by their inner pass alone and
/// skipped, the blocks around the bubble are not, so the mesh is two closed surfaces (Euler characteristic 4),
/// the bubble's facing inwards, and the enclosed volume is the particles' (cube minus bubble, 2 %, the sphere's
/// band). The cube spans 7 blocks of 32 cells a side, so most of its blocks are interior.
#[test]
fn a_bubble_deep_in_the_fluid_keeps_its_surface() {
    let s = 0.02f32;
    let (c, rb) = (Vec3A::new(0.403, 0.391, 0.412), 0.1f32);
    let mut x = Vec::new();
    for i in 0..56 {
        for j in 0..56 {
            for k in 0..56 {
                let p = Vec3A::new(i as f32, j as f32, k as f32) * s;
                if p.distance(c) > rb {
                    x.push(p);
                }
            }
        }
    }
    let params = SurfaceParams::with_radius(0.5 * s);
    let m = reconstruct(&SurfaceInput { positions: &x, temperature_k: None, solid: None }, &params).expect("extent");
    assert_eq!(check_closed_manifold(&m), 4, "two closed surfaces of genus 0: the cube's and the bubble's");
    let cv = Vec3::from(c);
    let inner: Vec<usize> = (0..m.positions.len()).filter(|&v| m.positions[v].distance(cv) < 2.0 * rb).collect();
    assert!(inner.len() > 500, "{} vertices on the bubble", inner.len());
    // The bubble's normals point out of the fluid: into the bubble.
    assert!(inner.iter().all(|&v| (m.positions[v] - cv).dot(m.normals[v]) < 0.0));
    let (vol, _) = volume_area(&m);
    let v_particles = x.len() as f64 * f64::from(s).powi(3);
    assert!((vol / v_particles - 1.0).abs() < 0.02, "volume {vol} m^3 against {v_particles} m^3 of particles");
}
