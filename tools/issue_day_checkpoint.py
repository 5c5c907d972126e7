#!/usr/bin/env python3
"""Rewrites a Volcano checkpoint for another build's pipeline file: a measuring instrument (never part of the
tests), for the README's comparison of the paper-scale eruption with the build of the day issue 14 was filed
(b4cae26) from the same particle state.

That build cannot read `pipelines/eruption_paper.toml` (the file and several of its keys came later) nor reach
the eruption's later states in reasonable time (6-10 s a step after its first pulse, 8350 steps for the 6 s), so
the state of a checkpoint written by this build is handed to it under a pipeline file in its own keys
(`tools/issue_day_eruption_paper.toml`):

    python3 tools/issue_day_checkpoint.py IN.ckpt OUT.ckpt tools/issue_day_eruption_paper.toml \\
        --drop lava.viscous_velocity_change lava.pressure_acceleration boundary.heat_slot \\
               boundary.face_depth smoke.temperature

The header's pipeline text becomes the given file, its stages take the random streams and hidden state of the
stages of the same name (a stage the checkpoint lacks takes the first stage's stream and no state), a retried
step's limit on the next steps is dropped (that build has none), the columns named by --drop are left out (the
old build refuses a column its pipeline does not declare; it names the next one, so the list is found by
trying), and the particle data is copied byte for byte. The state hash in the header
is left as it was, and no longer matches: the old build needs its hash check turned off for this, in
`crates/volcano-run/src/lib.rs` of the worktree (`if hash != c.meta.state_hash && std::env::var_os(
"VOLCANO_MEASURE_ANY_HASH").is_none() {`), then `VOLCANO_MEASURE_ANY_HASH=1 volcano resume OUT.ckpt --max-steps 30`.
"""
import argparse
import json
import struct
import tomllib

p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
p.add_argument("input")
p.add_argument("output")
p.add_argument("pipeline", help="the pipeline file the other build resumes with")
p.add_argument("--drop", nargs="*", default=[], help="columns to leave out, as phase.column")
args = p.parse_args()

with open(args.input, "rb") as f:
    magic = f.readline()
    if magic != b"VOLCANO-CHECKPOINT 1\n":
        raise SystemExit(f"{args.input}: not a Volcano checkpoint")
    (length,) = struct.unpack("<Q", f.read(8))
    header = json.loads(f.read(length))
    data = f.read()
text = open(args.pipeline, encoding="utf-8").read()
names = [s.get("name", s["type"]) for s in tomllib.loads(text).get("stage", [])]

saved = {s["name"]: s for s in header["state"]["stages"]}
first = header["state"]["stages"][0]
header["state"]["stages"] = [
    {"name": n, "rng": saved.get(n, first)["rng"], "state": saved[n]["state"] if n in saved else None} for n in names
]
header["state"].pop("dt_limit_s", None)
header["meta"]["pipeline_text"] = text
header["meta"]["pipeline_file"] = args.pipeline
header.pop("pipeline_text_hash", None)

drop = set(args.drop)
out = bytearray()


def copy(span):
    start = len(out)
    out.extend(data[span[0] : span[1]])
    return [start, len(out)]


for phase in header["phases"]:
    phase["ids"] = copy(phase["ids"])
    kept = []
    for c in phase["columns"]:
        if f"{phase['phase']}.{c['name']}" not in drop:
            c["bytes"] = copy(c["bytes"])
            kept.append(c)
    phase["columns"] = kept

encoded = json.dumps(header, separators=(",", ":")).encode()
with open(args.output, "wb") as g:
    g.write(magic)
    g.write(struct.pack("<Q", len(encoded)))
    g.write(encoded)
    g.write(out)
print(f"{args.output}: stages {', '.join(names)}; t = {header['state']['time_s']} s, step {header['state']['step']}")
