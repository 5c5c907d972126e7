//! Writes a synthetic free-surface fluid (`volcano_stages::surface::marching_cubes::wave_block`) as a binary PLY with
//! temperatures: the particles of the side-by-side surface reconstruction comparison (`scripts/surface_peer.sh`).
//!
//! usage: cargo run --release --example surface_particles -- N OUT.ply [SPACING_M (0.05)]

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let (Some(n), Some(out)) = (args.get(1), args.get(2)) else {
        anyhow::bail!("usage: surface_particles N OUT.ply [SPACING_M]");
    };
    let n: usize = n.parse().map_err(|_| anyhow::anyhow!("N must be a particle count, not `{n}`"))?;
    let spacing: f32 = match args.get(3) {
        Some(s) => s.parse().map_err(|_| anyhow::anyhow!("SPACING_M must be a length, not `{s}`"))?,
        None => 0.05,
    };
    let (x, t) = volcano_stages::surface::marching_cubes::wave_block(n, spacing);
    std::fs::write(out, volcano_io::particle_file::points_ply(&x, &[("temperature", &t)]))?;
    println!("{} particles at spacing {spacing} m -> {out}", x.len());
    Ok(())
}
