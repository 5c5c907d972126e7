//! SPH smoothing kernels in 3D with support radius h (W = 0 for r >= h): Monaghan's cubic spline and
//! Wendland C2. Kernels are types with plain methods, so a stage is generic over its kernel and dispatches once
//! per run ([`with_kernel!`]), never per particle.

use glam::Vec3A;

use crate::scene::KernelKind;

/// A radially symmetric kernel with compact support h.
pub trait Kernel: Copy + Send + Sync + std::fmt::Debug {
    fn new(h: f32) -> Self;
    /// Support radius, m.
    fn h(&self) -> f32;
    /// W(r), 1/m^3.
    fn w(&self, r: f32) -> f32;
    /// (dW/dr) / r, so that grad W(x) = x * grad_factor(|x|); finite at r = 0 (where the gradient is zero).
    fn grad_factor(&self, r: f32) -> f32;

    /// W(0), the self contribution.
    fn w0(&self) -> f32 {
        self.w(0.0)
    }

    /// grad_x W(x), 1/m^4. Odd in x.
    #[inline]
    fn grad(&self, x: Vec3A) -> Vec3A {
        x * self.grad_factor(x.length())
    }

    /// Brookshaw's approximation of the Laplacian weight used by eq 5 and by Morris et al. 1997:
    /// 2 (x . grad W) / (|x|^2 + 0.01 h^2) <= 0, 1/m^5. Multiply by (m_j / rho_j) (A_i - A_j) and sum.
    #[inline]
    fn laplacian_weight(&self, x: Vec3A) -> f32 {
        -self.diffusion_weight(x.length())
    }

    /// r dW/dr = |x|^2 grad_factor(|x|) = x . grad W, 1/m^3 (kernels override it without the division of
    /// grad_factor).
    #[inline]
    fn r_dw_dr(&self, r: f32) -> f32 {
        r * r * self.grad_factor(r)
    }

    /// The same weight with the diffusive sign, G(r) = -2 (x . grad W) / (|x|^2 + 0.01 h^2) >= 0 at distance r,
    /// 1/m^5: lap A_i = sum_j (m_j / rho_j) G_ij (A_j - A_i) (eq 5, Morris et al. 1997).
    #[inline]
    fn diffusion_weight(&self, r: f32) -> f32 {
        (-2.0 * self.r_dw_dr(r) / (r * r + 0.01 * self.h() * self.h())).max(0.0)
    }

    /// W for four distances at once, each lane the same bits as [`Kernel::w`] (SIMD where a kernel overrides it;
    /// lane by lane otherwise).
    #[inline]
    fn w4(&self, r: glam::Vec4) -> glam::Vec4 {
        glam::Vec4::new(self.w(r.x), self.w(r.y), self.w(r.z), self.w(r.w))
    }

    /// [`Kernel::grad_factor`] for four distances at once, each lane the same bits (SIMD where a kernel
    /// overrides it; lane by lane otherwise).
    #[inline]
    fn grad_factor4(&self, r: glam::Vec4) -> glam::Vec4 {
        glam::Vec4::new(self.grad_factor(r.x), self.grad_factor(r.y), self.grad_factor(r.z), self.grad_factor(r.w))
    }

    /// r dW/dr for four distances at once (SIMD where a kernel overrides it; lane by lane otherwise).
    #[inline]
    fn r_dw_dr4(&self, r: glam::Vec4) -> glam::Vec4 {
        glam::Vec4::new(self.r_dw_dr(r.x), self.r_dw_dr(r.y), self.r_dw_dr(r.z), self.r_dw_dr(r.w))
    }

    /// [`Kernel::diffusion_weight`] for four distances given as squared distances `r2`.
    #[inline]
    fn diffusion_weight4(&self, r2: glam::Vec4) -> glam::Vec4 {
        let h2 = glam::Vec4::splat(0.01 * self.h() * self.h());
        (-2.0 * self.r_dw_dr4(r2.sqrt()) / (r2 + h2)).max(glam::Vec4::ZERO)
    }

    /// r dW/dr for four distances, each lane the same bits as [`Kernel::r_dw_dr`] (lane by lane unless a kernel
    /// overrides it; [`Kernel::r_dw_dr4`] may round otherwise).
    #[inline]
    fn r_dw_dr4_exact(&self, r: glam::Vec4) -> glam::Vec4 {
        glam::Vec4::new(self.r_dw_dr(r.x), self.r_dw_dr(r.y), self.r_dw_dr(r.z), self.r_dw_dr(r.w))
    }

    /// [`Kernel::diffusion_weight`] for four distances `r`, each lane the same bits (for stages whose results
    /// must not move when a loop goes four-wide).
    #[inline]
    fn diffusion_weight4_exact(&self, r: glam::Vec4) -> glam::Vec4 {
        let h2 = glam::Vec4::splat(0.01 * self.h() * self.h());
        (-2.0 * self.r_dw_dr4_exact(r) / (r * r + h2)).max(glam::Vec4::ZERO)
    }
}

/// Four neighbours of a particle at once, structure of arrays: their rows, the offsets xi - x_j per axis and
/// the distances, each lane the same bits as `(xi - x_j).length()` (sqrt((x^2 + y^2) + z^2), as `Vec3A` takes
/// it). For the pair loops that evaluate kernels four at a time.
#[derive(Debug, Clone, Copy)]
pub struct Offsets4 {
    pub j: [usize; 4],
    pub dx: glam::Vec4,
    pub dy: glam::Vec4,
    pub dz: glam::Vec4,
    pub r: glam::Vec4,
}

impl Offsets4 {
    /// `js`: four neighbour rows into `pos`.
    #[inline]
    pub fn new(xi: Vec3A, pos: &[Vec3A], js: &[u32]) -> Self {
        use glam::Vec4;
        let j = [js[0] as usize, js[1] as usize, js[2] as usize, js[3] as usize];
        let d = j.map(|j| xi - pos[j]);
        let dx = Vec4::new(d[0].x, d[1].x, d[2].x, d[3].x);
        let dy = Vec4::new(d[0].y, d[1].y, d[2].y, d[3].y);
        let dz = Vec4::new(d[0].z, d[1].z, d[2].z, d[3].z);
        Offsets4 { j, dx, dy, dz, r: (dx * dx + dy * dy + dz * dz).sqrt() }
    }
}

/// `acc + sum_j mass(j) W(|xi - pos_j|)` over the neighbours `row`, as the plain loop
/// `for j in row { acc += mass(j) * k.w((xi - pos[j]).length()) }` computes it, bit for bit: the distances
/// and kernel values four at a time ([`Kernel::w4`], the same operations lane by lane), the products added one
/// by one in row order. The density sum of the pressure solvers (eq 7).
#[inline]
pub fn kernel_sum<K: Kernel>(
    k: &K,
    xi: Vec3A,
    pos: &[Vec3A],
    row: &[u32],
    mass: impl Fn(usize) -> f32,
    mut acc: f32,
) -> f32 {
    let mut chunks = row.chunks_exact(4);
    for c in &mut chunks {
        let o = Offsets4::new(xi, pos, c);
        let f = glam::Vec4::from_array(o.j.map(&mass)) * k.w4(o.r);
        acc += f.x;
        acc += f.y;
        acc += f.z;
        acc += f.w;
    }
    for &j in chunks.remainder() {
        acc += mass(j as usize) * k.w((xi - pos[j as usize]).length());
    }
    acc
}

/// The offsets of a particle's neighbours in a full cubic lattice of `spacing_m` within `support_m` (itself
/// excluded): the prototype neighbourhood of solvers' precomputed factors.
pub fn lattice_neighbourhood(support_m: f32, spacing_m: f32) -> Vec<Vec3A> {
    let n = (support_m / spacing_m).ceil() as i32 + 1;
    let mut out = Vec::new();
    for i in -n..=n {
        for j in -n..=n {
            for l in -n..=n {
                let x = Vec3A::new(i as f32, j as f32, l as f32) * spacing_m;
                if x.length() < support_m && (i, j, l) != (0, 0, 0) {
                    out.push(x);
                }
            }
        }
    }
    out
}

/// Brookshaw's Laplacian weight ([`Kernel::diffusion_weight`], the G of eq 5) normalised on the scene's particle
/// lattice, for the diffusion stages (heat, eq 4-5, and the viscous force): `weight(r) = G(r) / lambda` with
/// lambda = (1/2) sum_j V G(|x_j|) x_j^2 over the full lattice neighbourhood of `spacing_m` (V = spacing^3), what
/// the SPH Laplacian gives for A = x^2, whose Laplacian is 2 (the sum's continuum limit is 1). The lattice sum is
/// short of it by the kernel's discrete second moment and by the 0.01 h^2 regulariser: lambda = 0.9915 for the
/// cubic spline at a support of 2 spacings (0.71 at 1.5, 0.949 at 2.5), so without the normalisation heat
/// conducted, and viscosity dragged, 0.85 % too weakly at every resolution (the fitted diffusivity converged to
/// -0.87 %, not to the true one). lambda depends only on the kernel and the support in spacings, so the factor
/// is one number per stage; pairs stay symmetric bit for bit (G(r) times one constant).
#[derive(Debug, Clone, Copy)]
pub struct DiffusionWeight<K: Kernel> {
    kernel: K,
    scale: f32,
}

impl<K: Kernel> DiffusionWeight<K> {
    /// The weight of `kernel` on a lattice of `spacing_m`; a spacing that gives no lattice neighbour (or no
    /// finite sum) leaves G as it is.
    pub fn new(kernel: K, spacing_m: f32) -> Self {
        let lambda = lattice_laplacian(&kernel, spacing_m);
        let scale = if lambda.is_finite() && lambda > 0.0 { (1.0 / lambda) as f32 } else { 1.0 };
        DiffusionWeight { kernel, scale }
    }

    /// 1 / lambda.
    pub fn scale(&self) -> f32 {
        self.scale
    }

    /// G(r) / lambda, 1/m^5.
    #[inline]
    pub fn weight(&self, r: f32) -> f32 {
        self.kernel.diffusion_weight(r) * self.scale
    }

    /// [`DiffusionWeight::weight`] for four squared distances, each lane as `weight(sqrt(r2))` of
    /// [`Kernel::diffusion_weight4`].
    #[inline]
    pub fn weight4(&self, r2: glam::Vec4) -> glam::Vec4 {
        self.kernel.diffusion_weight4(r2) * self.scale
    }

    /// [`DiffusionWeight::weight`] for four distances, each lane the same bits
    /// ([`Kernel::diffusion_weight4_exact`]).
    #[inline]
    pub fn weight4_exact(&self, r: glam::Vec4) -> glam::Vec4 {
        self.kernel.diffusion_weight4_exact(r) * self.scale
    }
}

/// Where a wall's boundary condition holds: on its face, not on its first particle layer (Morris et al. 1997's
/// no-slip walls, used for the viscous walls and the fixed-temperature mountain alike). A wall particle b lies
/// `depth_b` behind the face along its normal n_b (`attrs::FACE_DEPTH`); a fluid particle a lies
/// d_a = (x_a - x_b) . n_b - depth_b in front of it. Extrapolating linearly from a through the wall value u_w on
/// the face gives b the value u_b = u_w + (u_w - u_a) depth_b / d_a, so the pair's exchange C (u_b - u_a) is
/// beta C (u_w - u_a) with beta = 1 + depth_b / d_a: the wall's value enters at the face. On a lattice wall (the
/// face half a spacing in front of its first layer, the fluid's first layer half a spacing behind it) beta = 2
/// for every pair that couples the two layers; without it (beta = 1) the condition sits on the first wall layer,
/// half a spacing behind the face. d_a is taken as at least half a spacing, the distance at which the collision
/// holds fluid particles (a closer one is in contact), so beta <= 1 + 2 depth_b / spacing. A depth of 0 puts the
/// face through the particle (beta = 1).
#[derive(Debug, Clone, Copy)]
pub struct WallFace {
    min_front_m: f32,
}

impl WallFace {
    pub fn new(spacing_m: f32) -> Self {
        Self { min_front_m: 0.5 * spacing_m }
    }

    /// beta of the pair (fluid particle at `x`, wall particle at `xb` with normal `nb` and depth `depth_b`).
    #[inline]
    pub fn factor(&self, x: Vec3A, xb: Vec3A, nb: Vec3A, depth_b: f32) -> f32 {
        let front = (x - xb).dot(nb) - depth_b;
        1.0 + depth_b / front.max(self.min_front_m)
    }
}

/// lambda of [`DiffusionWeight`]: (1/2) sum_j V G(|x_j|) x_j^2 over the lattice neighbourhood of `spacing_m`
/// (in f64); 0 when the spacing is not positive or the support holds more than 32 spacings.
pub fn lattice_laplacian<K: Kernel>(kernel: &K, spacing_m: f32) -> f64 {
    if !(spacing_m > 0.0 && kernel.h() / spacing_m <= 32.0) {
        return 0.0;
    }
    let v = f64::from(spacing_m).powi(3);
    0.5 * lattice_neighbourhood(kernel.h(), spacing_m)
        .iter()
        .map(|x| v * f64::from(kernel.diffusion_weight(x.length())) * f64::from(x.x) * f64::from(x.x))
        .sum::<f64>()
}

/// sum_j V G(|x_j|) / lambda over the lattice neighbourhood of `spacing_m` (in f64), 1/m^2: an explicit diffusion
/// step's rate per unit diffusivity for a particle with a full lattice neighbourhood (its stability limit is
/// 1 / (k times this)); 0 where [`lattice_laplacian`] is.
pub fn lattice_diffusion_rate<K: Kernel>(kernel: &K, spacing_m: f32) -> f64 {
    let lambda = lattice_laplacian(kernel, spacing_m);
    if lambda <= 0.0 {
        return 0.0;
    }
    let v = f64::from(spacing_m).powi(3);
    lattice_neighbourhood(kernel.h(), spacing_m)
        .iter()
        .map(|x| v * f64::from(kernel.diffusion_weight(x.length())))
        .sum::<f64>()
        / lambda
}

/// Monaghan's cubic spline with support h (the form used by SPlisHSPlasH).
#[derive(Copy, Clone, Debug)]
pub struct CubicSpline {
    h: f32,
    inv_h: f32,
    sigma: f32,
}

impl Kernel for CubicSpline {
    fn new(h: f32) -> Self {
        CubicSpline { h, inv_h: 1.0 / h, sigma: 8.0 / (std::f32::consts::PI * h * h * h) }
    }
    fn h(&self) -> f32 {
        self.h
    }
    #[inline]
    fn w(&self, r: f32) -> f32 {
        let q = r * self.inv_h;
        if q <= 0.5 {
            self.sigma * (6.0 * q * q * q - 6.0 * q * q + 1.0)
        } else if q < 1.0 {
            let t = 1.0 - q;
            self.sigma * 2.0 * t * t * t
        } else {
            0.0
        }
    }
    #[inline]
    fn w4(&self, r: glam::Vec4) -> glam::Vec4 {
        use glam::Vec4;
        // Both branches of `w`, each with its operations in its order, chosen per lane: the same bits.
        let q = r * self.inv_h;
        let sigma = Vec4::splat(self.sigma);
        let inner = sigma * (Vec4::splat(6.0) * q * q * q - Vec4::splat(6.0) * q * q + Vec4::ONE);
        let t = Vec4::ONE - q;
        let outer = sigma * 2.0 * t * t * t;
        let v = Vec4::select(q.cmple(Vec4::splat(0.5)), inner, outer);
        Vec4::select(q.cmplt(Vec4::ONE), v, Vec4::ZERO)
    }
    #[inline]
    fn grad_factor(&self, r: f32) -> f32 {
        let q = r * self.inv_h;
        // dW/dr = sigma / h * dW/dq; divided by r = q h.
        let s = self.sigma * self.inv_h * self.inv_h;
        if q <= 0.5 {
            s * (18.0 * q - 12.0)
        } else if q < 1.0 {
            let t = 1.0 - q;
            -s * 6.0 * t * t / q
        } else {
            0.0
        }
    }
    #[inline]
    fn grad_factor4(&self, r: glam::Vec4) -> glam::Vec4 {
        use glam::Vec4;
        // Both branches of `grad_factor` with its operations in its order, chosen per lane: the same bits.
        let q = r * self.inv_h;
        let s = Vec4::splat(self.sigma * self.inv_h * self.inv_h);
        let inner = s * (Vec4::splat(18.0) * q - Vec4::splat(12.0));
        let t = Vec4::ONE - q;
        let outer = -s * 6.0 * t * t / q;
        let v = Vec4::select(q.cmple(Vec4::splat(0.5)), inner, outer);
        Vec4::select(q.cmplt(Vec4::ONE), v, Vec4::ZERO)
    }
    #[inline]
    fn r_dw_dr(&self, r: f32) -> f32 {
        // r dW/dr = q dW/dq * sigma: no division by q.
        let q = r * self.inv_h;
        if q <= 0.5 {
            self.sigma * q * q * (18.0 * q - 12.0)
        } else if q < 1.0 {
            let t = 1.0 - q;
            -self.sigma * 6.0 * t * t * q
        } else {
            0.0
        }
    }
    #[inline]
    fn r_dw_dr4_exact(&self, r: glam::Vec4) -> glam::Vec4 {
        use glam::Vec4;
        // Both branches of `r_dw_dr` with its operations in its order, chosen per lane: the same bits.
        let q = r * self.inv_h;
        let inner = self.sigma * q * q * (Vec4::splat(18.0) * q - Vec4::splat(12.0));
        let t = Vec4::ONE - q;
        let outer = -self.sigma * 6.0 * t * t * q;
        let v = Vec4::select(q.cmple(Vec4::splat(0.5)), inner, outer);
        Vec4::select(q.cmplt(Vec4::ONE), v, Vec4::ZERO)
    }
    #[inline]
    fn r_dw_dr4(&self, r: glam::Vec4) -> glam::Vec4 {
        // Branch-free: W = sigma (2 (1 - q)^3 - 8 (1/2 - q)^3) with both powers clamped at 0, so
        // q dW/dq = sigma q (24 (1/2 - q)^2 - 6 (1 - q)^2) with the same clamps.
        let q = r * self.inv_h;
        let a = (glam::Vec4::ONE - q).max(glam::Vec4::ZERO);
        let b = (glam::Vec4::splat(0.5) - q).max(glam::Vec4::ZERO);
        self.sigma * q * (24.0 * b * b - 6.0 * a * a)
    }
}

/// Wendland C2 with support h.
#[derive(Copy, Clone, Debug)]
pub struct WendlandC2 {
    h: f32,
    inv_h: f32,
    sigma: f32,
}

impl Kernel for WendlandC2 {
    fn new(h: f32) -> Self {
        WendlandC2 { h, inv_h: 1.0 / h, sigma: 21.0 / (2.0 * std::f32::consts::PI * h * h * h) }
    }
    fn h(&self) -> f32 {
        self.h
    }
    #[inline]
    fn w(&self, r: f32) -> f32 {
        let q = r * self.inv_h;
        if q < 1.0 {
            let t = 1.0 - q;
            self.sigma * t * t * t * t * (1.0 + 4.0 * q)
        } else {
            0.0
        }
    }
    #[inline]
    fn w4(&self, r: glam::Vec4) -> glam::Vec4 {
        use glam::Vec4;
        // The operations of `w` in its order, zero outside the support: the same bits.
        let q = r * self.inv_h;
        let t = Vec4::ONE - q;
        let v = Vec4::splat(self.sigma) * t * t * t * t * (Vec4::ONE + 4.0 * q);
        Vec4::select(q.cmplt(Vec4::ONE), v, Vec4::ZERO)
    }
    #[inline]
    fn grad_factor(&self, r: f32) -> f32 {
        let q = r * self.inv_h;
        if q < 1.0 {
            let t = 1.0 - q;
            // dW/dq = -20 q (1 - q)^3; divided by r = q h.
            -20.0 * self.sigma * self.inv_h * self.inv_h * t * t * t
        } else {
            0.0
        }
    }
    #[inline]
    fn grad_factor4(&self, r: glam::Vec4) -> glam::Vec4 {
        use glam::Vec4;
        let q = r * self.inv_h;
        let t = Vec4::ONE - q;
        let v = Vec4::splat(-20.0 * self.sigma * self.inv_h * self.inv_h) * t * t * t;
        Vec4::select(q.cmplt(Vec4::ONE), v, Vec4::ZERO)
    }
    #[inline]
    fn r_dw_dr(&self, r: f32) -> f32 {
        let q = r * self.inv_h;
        if q < 1.0 {
            let t = 1.0 - q;
            -20.0 * self.sigma * q * q * t * t * t
        } else {
            0.0
        }
    }
    #[inline]
    fn r_dw_dr4(&self, r: glam::Vec4) -> glam::Vec4 {
        let q = r * self.inv_h;
        let t = (glam::Vec4::ONE - q).max(glam::Vec4::ZERO);
        -20.0 * self.sigma * q * q * t * t * t
    }
}

/// Runs `$body` with `$K` bound to the kernel type of `$kind`: one dispatch per stage run.
#[macro_export]
macro_rules! with_kernel {
    ($kind:expr, $K:ident => $body:expr) => {
        match $kind {
            $crate::scene::KernelKind::CubicSpline => {
                type $K = $crate::kernel::CubicSpline;
                $body
            }
            $crate::scene::KernelKind::WendlandC2 => {
                type $K = $crate::kernel::WendlandC2;
                $body
            }
        }
    };
}

/// W(0) of the scene's kernel (for diagnostics and tests).
pub fn w0(kind: KernelKind, h: f32) -> f32 {
    with_kernel!(kind, K => K::new(h).w0())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Integral of W over its support by the midpoint rule in r: 4 pi int_0^h r^2 W(r) dr, 20000 intervals.
    fn integral<K: Kernel>(k: K) -> f64 {
        let n = 20_000;
        let dr = f64::from(k.h()) / n as f64;
        (0..n)
            .map(|i| {
                let r = (i as f64 + 0.5) * dr;
                4.0 * std::f64::consts::PI * r * r * f64::from(k.w(r as f32)) * dr
            })
            .sum()
    }

    fn check<K: Kernel>() {
        for h in [0.02f32, 0.1, 1.0] {
            let k = K::new(h);
            assert!((integral(k) - 1.0).abs() < 1e-3, "{k:?}: integral {}", integral(k));
            assert_eq!(k.w(h), 0.0);
            assert_eq!(k.w(1.5 * h), 0.0);
            assert_eq!(k.grad(Vec3A::new(h, 0.0, 0.0)), Vec3A::ZERO);
            assert_eq!(k.grad(Vec3A::ZERO), Vec3A::ZERO);
            for x in [Vec3A::new(0.1, 0.2, -0.3), Vec3A::new(0.45, 0.0, 0.1), Vec3A::new(-0.3, 0.5, 0.6)] {
                let x = x * h;
                // Odd gradient.
                assert_eq!(k.grad(-x), -k.grad(x));
                // Gradient equals the finite difference of W along x.
                let r = x.length();
                let e = 1e-3 * h;
                let dwdr = (k.w(r + e) - k.w(r - e)) / (2.0 * e);
                let g = k.grad(x).dot(x / r);
                assert!((g - dwdr).abs() <= 2e-3 * dwdr.abs().max(k.w0() / h), "{k:?} r {r}: {g} vs {dwdr}");
                // The Laplacian weight is negative (W decreases) inside the support.
                assert!(k.laplacian_weight(x) < 0.0);
            }
        }
    }

    /// The division-free r dW/dr of each kernel equals r^2 grad_factor(r).
    fn r_dw_dr_matches<K: Kernel>() {
        let k = K::new(0.04);
        for i in 1..400 {
            let r = 0.0001 * i as f32;
            let (a, b) = (k.r_dw_dr(r), r * r * k.grad_factor(r));
            assert!((a - b).abs() <= 1e-5 * b.abs().max(1.0), "r = {r}: {a} vs {b}");
        }
    }

    #[test]
    fn r_dw_dr_is_r2_grad_factor() {
        r_dw_dr_matches::<CubicSpline>();
        r_dw_dr_matches::<WendlandC2>();
    }

    /// The four-lane forms equal the scalar ones (past the support too).
    fn four_lanes_match<K: Kernel>() {
        let k = K::new(0.04);
        for i in 0..120 {
            let r = glam::Vec4::new(0.0004 * i as f32, 0.00041 * i as f32, 0.0002 * i as f32 + 0.001, 0.035);
            let (a, g) = (k.r_dw_dr4(r), k.diffusion_weight4(r * r));
            for l in 0..4 {
                let (b, h) = (k.r_dw_dr(r[l]), k.diffusion_weight(r[l]));
                assert!((a[l] - b).abs() <= 1e-5 * b.abs().max(1.0), "r = {}: {} vs {b}", r[l], a[l]);
                assert!((g[l] - h).abs() <= 1e-5 * h.abs().max(1.0), "r = {}: {} vs {h}", r[l], g[l]);
            }
        }
    }

    #[test]
    fn four_lane_kernels_match_the_scalar_ones() {
        four_lanes_match::<CubicSpline>();
        four_lanes_match::<WendlandC2>();
    }

    /// W, the gradient factor and the exact diffusion weight four at a time are the scalar values bit for bit (the solvers' state hashes
    /// rest on it): at 0, at the branch point h / 2 and the support h exactly, past it, at NaN, and at a
    /// thousand distances between; and the density sum over a row of jittered neighbours is the plain loop's.
    fn four_lanes_are_the_scalar_bits<K: Kernel>() {
        let k = K::new(0.04);
        let mut r: Vec<f32> = vec![0.0, 0.02, 0.04, 0.0400001, 0.05, f32::NAN, 1e-9, 0.01999999, 0.02000001];
        r.extend((0..1000).map(|i| 0.045 * i as f32 / 999.0));
        for c in r.chunks(4).filter(|c| c.len() == 4) {
            let v = glam::Vec4::from_slice(c);
            let (w, g, d) = (k.w4(v), k.grad_factor4(v), k.diffusion_weight4_exact(v));
            for l in 0..4 {
                assert_eq!(w[l].to_bits(), k.w(c[l]).to_bits(), "W at r = {}", c[l]);
                assert_eq!(g[l].to_bits(), k.grad_factor(c[l]).to_bits(), "grad factor at r = {}", c[l]);
                assert_eq!(d[l].to_bits(), k.diffusion_weight(c[l]).to_bits(), "diffusion weight at r = {}", c[l]);
            }
        }
        let mut state = 7u64;
        let mut next = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 40) as f32 / (1u64 << 24) as f32 - 0.5
        };
        let pos: Vec<Vec3A> = (0..37).map(|_| Vec3A::new(next(), next(), next()) * 0.07).collect();
        let mass: Vec<f32> = (0..37).map(|_| 1.0 + next()).collect();
        let row: Vec<u32> = (1..37).collect();
        for len in [0, 3, 4, 9, 36] {
            let plain = row[..len]
                .iter()
                .fold(0.5f32, |acc, &j| acc + mass[j as usize] * k.w((pos[0] - pos[j as usize]).length()));
            let four = kernel_sum(&k, pos[0], &pos, &row[..len], |j| mass[j], 0.5);
            assert_eq!(four.to_bits(), plain.to_bits(), "{len} neighbours");
        }
    }

    #[test]
    fn four_lane_density_terms_are_the_scalar_bits() {
        four_lanes_are_the_scalar_bits::<CubicSpline>();
        four_lanes_are_the_scalar_bits::<WendlandC2>();
    }

    /// The normalised weight makes the lattice Laplacian of a quadratic exact: sum_j V G'(r_j) (A_j - A_i) = 2
    /// for A = x^2 and A = x^2 + y z - 3 y (the linear and mixed terms cancel on the symmetric lattice) at
    /// any support in spacings; lambda itself is the cubic spline's 0.99155 at 2 spacings (the 0.85 % the
    /// unnormalised heat and viscosity lost), and a spacing with no lattice neighbour leaves G as it is.
    fn lattice_laplacian_is_exact<K: Kernel>() {
        for support in [1.5f32, 2.0, 2.5, 3.0] {
            let s = 0.01f32;
            let w = DiffusionWeight::new(K::new(support * s), s);
            for a in [|x: Vec3A| x.x * x.x, |x: Vec3A| x.x * x.x + x.y * x.z - 3.0 * x.y] {
                let v = f64::from(s).powi(3);
                let lap: f64 = lattice_neighbourhood(support * s, s)
                    .iter()
                    .map(|&x| v * f64::from(w.weight(x.length())) * f64::from(a(x) - a(Vec3A::ZERO)))
                    .sum();
                assert!((lap - 2.0).abs() < 1e-5, "support {support}: {lap}");
            }
        }
        assert_eq!(DiffusionWeight::new(K::new(0.02), 0.0).scale(), 1.0);
        assert_eq!(DiffusionWeight::new(K::new(0.02), 0.05).scale(), 1.0);
    }

    #[test]
    fn diffusion_weights_are_exact_on_the_lattice() {
        lattice_laplacian_is_exact::<CubicSpline>();
        lattice_laplacian_is_exact::<WendlandC2>();
        let lambda = lattice_laplacian(&CubicSpline::new(0.02), 0.01);
        assert!((lambda - 0.99155).abs() < 1e-4, "{lambda}");
    }

    /// The lattice's explicit diffusion rate is the one the heat stage reports for a particle with a full
    /// lattice neighbourhood (`tests/heat.rs` measures the limit 0.232005 s^2 / k for the cubic spline at two
    /// spacings); it scales as 1 / s^2.
    #[test]
    fn the_lattice_diffusion_rate_is_the_explicit_limit() {
        for s in [0.01f32, 0.0041667] {
            let rate = lattice_diffusion_rate(&CubicSpline::new(2.0 * s), s);
            let limit = 1.0 / rate / f64::from(s * s);
            assert!((limit - 0.232005).abs() < 1e-4, "spacing {s}: {limit} s^2 / k");
        }
        assert_eq!(lattice_diffusion_rate(&CubicSpline::new(0.02), 0.0), 0.0);
    }

    #[test]
    fn cubic_spline_is_normalised_odd_and_compact() {
        check::<CubicSpline>();
    }

    #[test]
    fn wendland_c2_is_normalised_odd_and_compact() {
        check::<WendlandC2>();
    }

    #[test]
    fn dispatch_picks_the_scene_kernel() {
        assert_eq!(w0(KernelKind::CubicSpline, 1.0), CubicSpline::new(1.0).w0());
        assert_eq!(w0(KernelKind::WendlandC2, 1.0), WendlandC2::new(1.0).w0());
        assert_ne!(w0(KernelKind::CubicSpline, 1.0), w0(KernelKind::WendlandC2, 1.0));
    }
}
