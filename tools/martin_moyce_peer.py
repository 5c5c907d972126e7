#!/usr/bin/env python3
"""SPlisHSPlasH on the Martin and Moyce (1952) dam break of pipelines/dam_break_martin_moyce.toml: a measuring
instrument (never part of the tests), for the README's comparison of the dimensionless front with the experiment.

Run through the peer's own environment (../shared/peers/splishsplash.sh installs it and sets LD_PRELOAD):
    LD_PRELOAD=/usr/lib/x86_64-linux-gnu/libGLdispatch.so.0 ~/.cache/volcano-peers/sph/bin/python \
        tools/martin_moyce_peer.py --method dfsph --spacing 0.01
It builds the scene with the peer script's own `scene()` (same kernel, support 4 r = 2 spacings, viscosity,
boundary) on this file's geometry (y up): tank interior [0, 1] x [0, 0.6] x [0, 0.1] m, water column a = 0.2 m
wide and 2a = 0.4 m high against the wall at x = 0. SPlisHSPlasH fills a block with particles at half a spacing
inside its faces, as Volcano does. It samples the front (largest particle x plus half a spacing, the fluid's edge)
every --every seconds and prints one JSON line: particles, steps, wall time, and the front.
"""
import argparse, json, os, sys, time, types

here = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.environ.get("VOLCANO_PEERS_DIR", os.path.join(here, "..", "..", "shared", "peers")))
import numpy as np
import pysplishsplash as sph
from splishsplash_dambreak import scene  # the peer's scene definition, unchanged

p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
p.add_argument("--method", choices=["wcsph", "pcisph", "dfsph"], required=True)
p.add_argument("--spacing", type=float, default=0.01, help="particle spacing [m] (radius = spacing / 2)")
p.add_argument("--stop", type=float, default=0.36)
p.add_argument("--every", type=float, default=0.005)
p.add_argument("--max-error", type=float, default=0.05, help="density error tolerance [percent]")
p.add_argument("--cfl-max", type=float, default=0.001, help="largest (and first) time step [s] of pcisph and dfsph")
p.add_argument("--mesh-offset-spacings", type=float, default=0.75, help="tank mesh outside the column, in spacings")
p.add_argument("--viscosity", type=float, default=0.001, help="the peer's standard viscosity [m^2/s] (its script uses 0.01; the pipeline file 0.001)")
p.add_argument("--boundary", choices=["akinci2012", "bender2019"], default="akinci2012")
a = p.parse_args()
r = a.spacing / 2
off = a.mesh_offset_spacings * a.spacing
# The peer fills a block with the lattice points strictly inside it (a 0.2 m block at 0.02 m gets 9 per axis): a box
# half a spacing larger on every side puts them at s/2 .. a - s/2 like Volcano's column (20 x 40 x 10 = 8000 at
# 0.01 m); `fluid_particles` and `initial_x_range_m` (after the first step) in the output check it. Akinci boundary
# particles sit on the tank's mesh; the column must start at rest there: with the mesh half a spacing outside the
# column (fluid 2 r from the boundary particles) the first step throws the column's toe out at about 3 m/s
# (measured: the front at 2.5 m/s from t = 0, Z = 2.5 at T = 1.2 where the experiment has 1.44); with the mesh a
# spacing outside (3 r, --mesh-offset-spacings 1) the column first falls into the gap (about 0.65 r in 0.05 s) and
# its front starts late. Between them, 0.75 (the default) neither throws nor drops the column by more than 0.3 r; the
# README gives the front at each. The peer's own dam break leaves 4 r. Volume maps (bender2019) with the mesh on the column's faces blew up in the first steps here.
ns = types.SimpleNamespace(radius=r, method=a.method, boundary=a.boundary, dt=None, stiffness=5.0e4,
                           cfl_factor=1.0, cfl_max=a.cfl_max, max_error=a.max_error,
                           tank_min=[-off] * 3, tank_max=[1.0 + off, 0.6 + off, 0.1 + off],
                           fluid_min=[-r, -r, -r], fluid_max=[0.2 + r, 0.4 + r, 0.1 + r])
cfg = scene(ns)
cfg["Materials"][0]["Standard viscosity"]["viscosity"] = a.viscosity
work = os.path.join(os.environ.get("TMPDIR", "/tmp"), f"mm-peer-{os.getpid()}")
os.makedirs(work, exist_ok=True)
path = os.path.join(work, "scene.json")
json.dump(cfg, open(path, "w"))
base = sph.Exec.SimulatorBase()
base.init(sceneFile=path, useGui=False, outputDir=work, stopAt=a.stop, useCache=False, initialPause=False)
base.initSimulation()
sim = sph.Simulation.getCurrent(); fm = sim.getFluidModel(0); tm = sph.TimeManager.getCurrent()
front, wall, xs0 = [], [], None
samples = [round(a.every * k, 6) for k in range(0, int(a.stop / a.every + 1e-9) + 1)]


def positions():
    n = fm.numActiveParticles()
    return np.asarray(fm.getFieldBuffer("position")).reshape(-1, 3)[:n]


def cb():
    global xs0
    wall.append(time.perf_counter())
    t = tm.getTime()
    if xs0 is None:
        xs0 = positions().copy()
    while samples and t >= samples[0] - 1e-9:
        front.append([samples.pop(0), float(positions()[:, 0].max()) + r])


base.setTimeStepCB(cb)
base.runSimulation()
n = int(fm.numActiveParticles()); base.cleanup()
print(json.dumps({"peer": "SPlisHSPlasH", "method": a.method, "spacing_m": a.spacing, "viscosity_m2_s": a.viscosity,
                  "mesh_offset_spacings": a.mesh_offset_spacings, "fluid_particles": n,
                  "initial_x_range_m": [float(xs0[:, 0].min()), float(xs0[:, 0].max())] if xs0 is not None else None,
                  "initial_y_max_m": float(xs0[:, 1].max()) if xs0 is not None else None,
                  "steps": len(wall), "loop_wall_s": wall[-1] - wall[0] if wall else 0.0, "front_m": front}))
