//! A seeded mutation fuzzer over every pipeline file in `pipelines/` (issue 15): a few hundred mutants (values
//! swapped for hostile ones, keys dropped or invented, lines deleted, duplicated or cut) go through `check` (load
//! and build within a memory budget); the accepted ones run a few steps into a nested output folder. Asserted:
//! no panic (neither escaping nor caught by the run loop), every refusal a message naming the file and a line,
//! and nothing written outside the output folder. The readers of PLY particle files and checkpoints get the same
//! treatment with mutated and truncated bytes. Seeded: the same mutants every run (`VOLCANO_FUZZ_SEED` and
//! `VOLCANO_FUZZ_MUTANTS` change them).

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};

use volcano_run::{PipelineInput, RunFailure, RunOptions};

use crate::common;

/// splitmix64: a small seeded generator, enough to pick mutations.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
    fn pick<'a, T>(&mut self, v: &'a [T]) -> &'a T {
        &v[self.below(v.len())]
    }
}

const NUMBERS: &[&str] = &[
    "0",
    "-1",
    "-0.0",
    "1e-30",
    "1e30",
    "-1e30",
    "3.4e38",
    "1e-45",
    "nan",
    "inf",
    "-inf",
    "4294967296",
    "2e-4",
    "1e9",
    "0.5",
    "7",
];
const STRINGS: &[&str] = &[
    "\"\"",
    "\"../../escaped\"",
    "\"/tmp/volcano-fuzz-absolute\"",
    "\"a\\u0000b\"",
    "\"lava\"",
    "\"boundary\"",
    "\"smoke\"",
    "\"pcisph\"",
    "\"remove\"",
    "\"ü\"",
    "[]",
    "{}",
    "true",
];

const PLY_COUNTS: &[&str] = &["vertex 4294967295", "vertex -1", "vertex 99999999999999", "vertex x"];
const PLY_TYPES: &[&str] = &["double temperature", "uchar temperature", "list uchar int temperature"];

/// One mutant of `text`.
fn mutate(text: &str, rng: &mut Rng) -> String {
    let lines: Vec<&str> = text.lines().collect();
    // Lines that assign a value (`key = value`), outside comments.
    let assignments: Vec<usize> =
        (0..lines.len()).filter(|&i| !lines[i].trim_start().starts_with('#') && lines[i].contains(" = ")).collect();
    let mut out: Vec<String> = lines.iter().map(|l| l.to_string()).collect();
    match rng.below(10) {
        0..=4 if !assignments.is_empty() => {
            // A value replaced: a hostile number, string or another type; inside an array, one element.
            let i = *rng.pick(&assignments);
            let (key, value) =
                out[i].split_once(" = ").map(|(k, v)| (k.to_string(), v.to_string())).unwrap_or_default();
            let replacement = if rng.below(2) == 0 { *rng.pick(NUMBERS) } else { *rng.pick(STRINGS) };
            let new_value = if value.starts_with('[') && value.contains(',') && rng.below(2) == 0 {
                let parts: Vec<&str> = value.trim_start_matches('[').trim_end_matches(']').split(',').collect();
                let k = rng.below(parts.len());
                let mut parts: Vec<String> = parts.iter().map(|p| p.trim().to_string()).collect();
                parts[k] = replacement.to_string();
                format!("[{}]", parts.join(", "))
            } else {
                replacement.to_string()
            };
            out[i] = format!("{key} = {new_value}");
        }
        5 if !assignments.is_empty() => {
            // A key dropped.
            out.remove(*rng.pick(&assignments));
        }
        6 if !assignments.is_empty() => {
            // A key invented next to a real one.
            let i = *rng.pick(&assignments);
            out.insert(i + 1, format!("no_such_key_{} = 1", rng.below(100)));
        }
        7 if !lines.is_empty() => {
            // A line duplicated (a duplicate key, or a second `[[stage]]` header).
            let i = rng.below(out.len());
            let l = out[i].clone();
            out.insert(i, l);
        }
        8 => {
            // The file cut at a random byte (on a char boundary).
            let mut cut = rng.below(text.len());
            while !text.is_char_boundary(cut) {
                cut -= 1;
            }
            return text[..cut].to_string();
        }
        _ if !lines.is_empty() => {
            // A line deleted.
            out.remove(rng.below(out.len()));
        }
        _ => {}
    }
    out.join("\n") + "\n"
}

/// Every file under `dir`, recursively.
fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            let p = e.path();
            if p.is_dir() { todo.push(p) } else { out.push(p) }
        }
    }
    out
}

fn env_u64(key: &str, default: u64) -> u64 {
    std::env::var(key).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

#[test]
fn mutated_pipeline_files_never_panic_and_every_refusal_names_file_and_line() {
    let seed = env_u64("VOLCANO_FUZZ_SEED", 15);
    let per_file = env_u64("VOLCANO_FUZZ_MUTANTS", 24) as usize;
    let mut rng = Rng(seed);
    let root = common::temp_dir("fuzz");
    let mut files: Vec<PathBuf> = std::fs::read_dir(common::repo().join("pipelines"))
        .expect("pipelines")
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    files.sort();
    let (mut refused, mut ran, mut big) = (0, 0, 0);
    let mut failures = Vec::new();
    for file in &files {
        let text = std::fs::read_to_string(file).expect("read");
        let stem = file.file_stem().and_then(|s| s.to_str()).unwrap_or("x").to_string();
        for k in 0..per_file {
            let mutant = mutate(&text, &mut rng);
            let name = format!("{stem}-mutant-{k}.toml");
            let input = PipelineInput::Text { name: name.clone(), text: mutant.clone() };
            if std::env::var_os("VOLCANO_FUZZ_VERBOSE").is_some() {
                eprintln!("{name}");
                let _ = std::fs::write(root.join(&name), &mutant);
            }
            // `check`: load and build within 256 MiB (what a mutant may cost here).
            let built = catch_unwind(AssertUnwindSafe(|| volcano_run::build_within(&input, Some(1), Some(256 << 20))));
            let built = match built {
                Err(_) => {
                    failures.push(format!("{name}: check panicked\n{mutant}"));
                    continue;
                }
                Ok(b) => b,
            };
            match built {
                Err(e) => {
                    refused += 1;
                    let m = e.to_string();
                    let located = m.starts_with(&format!("{name}:")) && e.line > 0;
                    if !located {
                        failures.push(format!("{name}: refusal without a line: {m}"));
                    }
                }
                Ok((p, _)) => {
                    if p.store().len() > 100_000 {
                        big += 1;
                        continue;
                    }
                    ran += 1;
                    // Nested, so that `..` escapes would land in folders this test can see.
                    let base = root.join(format!("{stem}-{k}"));
                    let out = base.join("a").join("b").join("out");
                    let opts = RunOptions {
                        out_dir: out.clone(),
                        threads: Some(1),
                        max_steps: Some(3),
                        memory_limit_bytes: Some(256 << 20),
                        ..Default::default()
                    };
                    let interrupt = volcano_core::run::Interrupt::new();
                    let r = catch_unwind(AssertUnwindSafe(|| volcano_run::run(&input, &opts, &interrupt)));
                    match r {
                        Err(_) => failures.push(format!("{name}: run panicked\n{mutant}")),
                        Ok(Err(e @ RunFailure::Panic { .. })) => failures.push(format!("{name}: {e}\n{mutant}")),
                        Ok(_) => {}
                    }
                    let outside: Vec<PathBuf> =
                        files_under(&base).into_iter().filter(|f| !f.starts_with(&out)).collect();
                    if !outside.is_empty() {
                        failures.push(format!("{name}: wrote outside --out: {outside:?}"));
                    }
                    let _ = std::fs::remove_dir_all(&base);
                }
            }
        }
    }
    assert!(!Path::new("/tmp/volcano-fuzz-absolute").exists(), "a mutant wrote at an absolute path");
    eprintln!(
        "{} mutants of {} files: {refused} refused, {ran} ran 3 steps, {big} too large to run here",
        files.len() * per_file,
        files.len()
    );
    assert!(failures.is_empty(), "{} failures:\n{}", failures.len(), failures.join("\n\n"));
    // The mix is meaningful: both refusals and accepted runs.
    assert!(refused > files.len() && ran > files.len(), "{refused} refused, {ran} ran");
}

/// The PLY particle reader on mutated and truncated bytes of a valid file: an error naming the file, never a
/// panic.
#[test]
fn mutated_ply_files_are_errors_not_panics() {
    let dir = common::temp_dir("fuzz-ply");
    let mut valid = b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nproperty float temperature\nend_header\n".to_vec();
    for v in [[0.0f32, 0.0, 0.0, 1400.0], [0.01, 0.0, 0.0, 1300.0], [0.0, 0.01, 0.0, 1200.0]] {
        for c in v {
            valid.extend_from_slice(&c.to_le_bytes());
        }
    }
    let path = dir.join("p.ply");
    std::fs::write(&path, &valid).expect("write");
    volcano_io::particle_file::read_ply_points(&path).expect("the valid file reads");
    let mut rng = Rng(env_u64("VOLCANO_FUZZ_SEED", 15));
    let header_end = valid.windows(11).position(|w| w == b"end_header\n").unwrap_or(0) + 11;
    for k in 0..400 {
        let mut bytes = valid.clone();
        match k % 4 {
            0 => bytes.truncate(rng.below(valid.len())),
            1 => {
                let i = rng.below(bytes.len());
                bytes[i] = rng.next() as u8;
            }
            2 => {
                // A header number made huge or negative.
                let count = *rng.pick(PLY_COUNTS);
                let text = String::from_utf8_lossy(&valid[..header_end]).replace("vertex 3", count);
                bytes = text.into_bytes();
                bytes.extend_from_slice(&valid[header_end..]);
            }
            _ => {
                let i = header_end + rng.below(valid.len() - header_end);
                bytes[i..i + 1].copy_from_slice(&[0xff]);
                let ty = *rng.pick(PLY_TYPES);
                let t = String::from_utf8_lossy(&bytes[..header_end]).replace("float temperature", ty);
                let mut b = t.into_bytes();
                b.extend_from_slice(&bytes[header_end..]);
                bytes = b;
            }
        }
        std::fs::write(&path, &bytes).expect("write");
        let r = catch_unwind(|| volcano_io::particle_file::read_ply_points(&path));
        match r {
            Err(_) => panic!("mutant {k} panicked: {:?}", String::from_utf8_lossy(&bytes)),
            Ok(Err(e)) => assert!(e.to_string().contains("p.ply"), "mutant {k}: {e}"),
            Ok(Ok(_)) => {}
        }
    }
}

/// The checkpoint reader on mutated and truncated bytes of a real checkpoint: an error naming the file (or, for
/// a mutation the format cannot see, a restore that the state hash refuses), never a panic.
#[test]
fn mutated_checkpoints_are_errors_not_panics() {
    let dir = common::temp_dir("fuzz-ckpt");
    let text = format!("{}{}{}", common::SMALL_SCENE, common::SMALL_BLOCK, common::SMALL_STAGES);
    let input = PipelineInput::Text { name: "small.toml".into(), text };
    let opts =
        RunOptions { out_dir: dir.join("run"), threads: Some(1), checkpoint_every_s: Some(0.05), ..Default::default() };
    let o = volcano_run::run(&input, &opts, &volcano_core::run::Interrupt::new()).expect("run");
    let valid = std::fs::read(o.checkpoints.first().expect("checkpoint")).expect("read");
    let mut rng = Rng(env_u64("VOLCANO_FUZZ_SEED", 15));
    let path = dir.join("m.ckpt");
    for k in 0..300 {
        let mut bytes = valid.clone();
        match k % 3 {
            0 => bytes.truncate(rng.below(valid.len())),
            1 => {
                for _ in 0..1 + rng.below(4) {
                    let i = rng.below(bytes.len());
                    bytes[i] = rng.next() as u8;
                }
            }
            _ => {
                // The header length made huge.
                let magic = b"VOLCANO-CHECKPOINT 1\n".len();
                let len = [u64::MAX, 1 << 40, 0, rng.next()][rng.below(4)];
                bytes[magic..magic + 8].copy_from_slice(&len.to_le_bytes());
            }
        }
        std::fs::write(&path, &bytes).expect("write");
        let ropts = RunOptions { out_dir: dir.join(format!("r{k}")), threads: Some(1), ..Default::default() };
        let r =
            catch_unwind(AssertUnwindSafe(|| volcano_run::resume(&path, &ropts, &volcano_core::run::Interrupt::new())));
        match r {
            Err(_) => panic!("mutant {k} panicked"),
            Ok(Err(e @ RunFailure::Panic { .. })) => panic!("mutant {k}: {e}"),
            Ok(Err(e)) => {
                let m = e.to_string();
                assert!(m.contains("m.ckpt") || m.contains("small.toml"), "mutant {k}: {m}");
            }
            Ok(Ok(_)) => {}
        }
    }
}
