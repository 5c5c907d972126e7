//! Pipeline files: TOML with a `[scene]` table, `[[block]]` initial particles and `[[stage]]` processes.
//!
//! Every error names the file, the line and column, the stage (or block) and the key at fault. Stage tables are
//! deserialized through typetag, whose errors only know the key names; this module maps them back to spans it
//! takes from the parsed document.

use std::collections::BTreeMap;
use std::fmt;
use std::ops::Range;
use std::path::Path;

use serde::Deserialize;
use thiserror::Error;
use toml::de::{DeTable, DeValue};
use volcano_core::block::Block;
use volcano_core::schedule::ScheduleError;
use volcano_core::stage::{nearest_name, stage_info, stage_infos};
use volcano_core::{BuildError, Pipeline, PipelineSpec, SceneConfig, Stage, StageEntry};

/// What is wrong.
#[derive(Debug, PartialEq)]
pub enum ErrorKind {
    /// The file cannot be read.
    Io(String),
    /// Not valid TOML.
    Syntax(String),
    /// `type = "..."` names no registered stage (or block) type.
    UnknownType { what: &'static str, found: String, known: Vec<String>, suggestion: Option<String> },
    /// A key that the table does not take.
    UnknownKey { key: String, expected: Vec<String>, suggestion: Option<String> },
    /// A required key is absent.
    MissingKey { key: String },
    /// A value of the wrong type or form.
    InvalidValue { message: String },
    /// A value outside its allowed range.
    OutOfRange { key: String, value: String, message: String },
    /// Initial particles outside the domain.
    OutsideDomain { message: String },
    /// Two initial blocks overlap.
    Overlap { message: String },
    /// The stage graph cannot be built.
    Schedule(ScheduleError),
    /// Setting up a stage or the store failed.
    Setup { message: String },
    /// The run's estimated memory exceeds the budget (checked before anything is allocated).
    Memory { message: String },
}

impl fmt::Display for ErrorKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ErrorKind::Io(m) => write!(f, "cannot read: {m}"),
            ErrorKind::Syntax(m) => write!(f, "TOML syntax error: {m}"),
            ErrorKind::UnknownType { what, found, known, suggestion } => {
                write!(f, "unknown {what} type `{found}`")?;
                if let Some(s) = suggestion {
                    write!(f, "; did you mean `{s}`?")?;
                }
                write!(f, " Known {what} types: {}", known.join(", "))
            }
            ErrorKind::UnknownKey { key, expected, suggestion } => {
                write!(f, "unknown key `{key}`")?;
                if let Some(s) = suggestion {
                    write!(f, "; did you mean `{s}`?")?;
                }
                if !expected.is_empty() {
                    write!(f, " Expected one of: {}", expected.join(", "))?;
                }
                Ok(())
            }
            ErrorKind::MissingKey { key } => write!(f, "missing required key `{key}`"),
            ErrorKind::InvalidValue { message } => write!(f, "invalid value: {message}"),
            ErrorKind::OutOfRange { key, value, message } => write!(f, "`{key}` = {value}: {message}"),
            ErrorKind::OutsideDomain { message } | ErrorKind::Overlap { message } => f.write_str(message),
            ErrorKind::Schedule(e) => write!(f, "{e}"),
            ErrorKind::Setup { message } | ErrorKind::Memory { message } => f.write_str(message),
        }
    }
}

/// An error in a pipeline file, located.
#[derive(Debug, Error, PartialEq)]
pub struct PipelineFileError {
    pub file: String,
    /// 1-based line (0 when the error has no place in the file).
    pub line: usize,
    /// 1-based column.
    pub column: usize,
    /// `stage `name` (type t)` or `block 2 (type t)` or `scene`.
    pub section: Option<String>,
    pub kind: ErrorKind,
}

impl fmt::Display for PipelineFileError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file)?;
        if self.line > 0 {
            write!(f, ":{}:{}", self.line, self.column)?;
        }
        write!(f, ": ")?;
        if let Some(s) = &self.section {
            write!(f, "{s}: ")?;
        }
        write!(f, "{}", self.kind)
    }
}

/// Spans of one table: its header and its keys.
#[derive(Debug, Clone, Default)]
struct TableSpans {
    header: Range<usize>,
    keys: BTreeMap<String, Range<usize>>,
}

impl TableSpans {
    fn of(span: Range<usize>, v: &DeValue<'_>, prefix: &str, out: &mut BTreeMap<String, Range<usize>>) {
        let _ = span;
        if let Some(t) = v.as_table() {
            for (k, val) in t {
                let name = format!("{prefix}{}", k.get_ref());
                out.insert(name.clone(), k.span());
                Self::of(val.span(), val.get_ref(), &format!("{name}."), out);
            }
        }
    }

    fn new(v: &toml::Spanned<DeValue<'_>>) -> Self {
        let mut keys = BTreeMap::new();
        Self::of(v.span(), v.get_ref(), "", &mut keys);
        TableSpans { header: v.span(), keys }
    }

    fn key(&self, key: &str) -> Range<usize> {
        self.keys.get(key).cloned().unwrap_or_else(|| self.header.clone())
    }
}

/// A pipeline file's text with the spans of its sections, kept to locate errors found after parsing.
#[derive(Debug, Clone)]
pub struct PipelineSource {
    pub file: String,
    pub text: String,
    scene: TableSpans,
    blocks: Vec<TableSpans>,
    stages: Vec<TableSpans>,
    /// `stage `name` (type t)` per stage, `block i (type t)` per block.
    stage_labels: Vec<String>,
    block_labels: Vec<String>,
}

impl PipelineSource {
    fn line_col(&self, offset: usize) -> (usize, usize) {
        let before = &self.text[..offset.min(self.text.len())];
        let line = before.matches('\n').count() + 1;
        let col = before.rfind('\n').map_or(before.len(), |p| before.len() - p - 1) + 1;
        (line, col)
    }

    fn err_at(&self, span: Option<Range<usize>>, section: Option<String>, kind: ErrorKind) -> PipelineFileError {
        let (line, column) = span.map_or((0, 0), |s| self.line_col(s.start));
        PipelineFileError { file: self.file.clone(), line, column, section, kind }
    }

    fn stage_err(&self, index: usize, key: Option<&str>, kind: ErrorKind) -> PipelineFileError {
        let spans = &self.stages[index];
        let span = key.map_or(spans.header.clone(), |k| spans.key(k));
        self.err_at(Some(span), Some(self.stage_labels[index].clone()), kind)
    }

    fn block_err(&self, index: usize, key: Option<&str>, kind: ErrorKind) -> PipelineFileError {
        let spans = &self.blocks[index];
        let span = key.map_or(spans.header.clone(), |k| spans.key(k));
        self.err_at(Some(span), Some(self.block_labels[index].clone()), kind)
    }

    fn stage_index(&self, name: &str) -> Option<usize> {
        self.stage_labels.iter().position(|l| l.starts_with(&format!("stage `{name}` ")))
    }

    /// A setup failure of a stage (or of a block, which has no stage index).
    fn setup_err(&self, stage: String, message: String) -> PipelineFileError {
        let kind = ErrorKind::Setup { message };
        match self.stage_index(&stage) {
            Some(i) => self.stage_err(i, None, kind),
            None => self.err_at(None, Some(stage), kind),
        }
    }

    /// Locates an error found while building the pipeline.
    pub fn locate(&self, e: BuildError) -> PipelineFileError {
        match e {
            BuildError::Scene(p) => self.err_at(
                Some(self.scene.key(p.key)),
                Some("scene".into()),
                ErrorKind::OutOfRange { key: p.key.into(), value: p.value, message: p.message },
            ),
            BuildError::Block { index, problem: p } => self.block_err(
                index,
                Some(p.key),
                ErrorKind::OutOfRange { key: p.key.into(), value: p.value, message: p.message },
            ),
            e @ BuildError::OutsideDomain { index, .. } => {
                self.block_err(index, None, ErrorKind::OutsideDomain { message: e.to_string() })
            }
            BuildError::Overlap { first, second, what } => self.block_err(
                second,
                None,
                ErrorKind::Overlap { message: format!("overlaps {}: {what}", self.block_labels[first]) },
            ),
            BuildError::StageParam { index, problem: p, .. } => self.stage_err(
                index,
                Some(p.key),
                ErrorKind::OutOfRange { key: p.key.into(), value: p.value, message: p.message },
            ),
            BuildError::Schedule(s) => {
                let (stage, key) = match &s {
                    ScheduleError::Cycle { stages, .. } => (stages.first().cloned(), None),
                    ScheduleError::Ambiguity { second, .. } => (Some(second.clone()), None),
                    ScheduleError::UnknownAfter { stage, .. } => (Some(stage.clone()), Some("after")),
                    ScheduleError::DuplicateName { name } => (Some(name.clone()), None),
                    ScheduleError::BadName { name, .. } => (Some(name.clone()), Some("name")),
                    ScheduleError::AfterItself { stage } => (Some(stage.clone()), Some("after")),
                    ScheduleError::MissingInput { stage, .. } => (Some(stage.clone()), None),
                };
                let index = match &s {
                    // The second stage of that name is the one at fault.
                    ScheduleError::DuplicateName { name } => self
                        .stage_labels
                        .iter()
                        .enumerate()
                        .filter(|(_, l)| l.starts_with(&format!("stage `{name}` ")))
                        .nth(1)
                        .map(|(i, _)| i),
                    _ => stage.as_deref().and_then(|n| self.stage_index(n)),
                };
                match index {
                    Some(i) => self.stage_err(i, key, ErrorKind::Schedule(s)),
                    None => self.err_at(None, None, ErrorKind::Schedule(s)),
                }
            }
            BuildError::Store { stage, source } => self.setup_err(stage, source.to_string()),
            BuildError::Prepare { stage, source } => self.setup_err(stage, source.to_string()),
            BuildError::Subcycle(e) => {
                // At the stage to split, or the one scheduled too late.
                let stage = match &e {
                    volcano_core::pipeline::SubcycleError::Mixed { stage, .. } => stage.clone(),
                    volcano_core::pipeline::SubcycleError::Order { before, .. } => before.clone(),
                };
                self.setup_err(stage, format!("scene.time_step.subcycle: {e}"))
            }
            e @ BuildError::Memory { block, stage, .. } => {
                let kind = ErrorKind::Memory { message: e.to_string() };
                match (block, stage) {
                    (Some(i), _) => self.block_err(i, None, kind),
                    (None, Some(k)) => self.stage_err(k, None, kind),
                    (None, None) => self.err_at(Some(self.scene.key("spacing_m")), Some("scene".into()), kind),
                }
            }
            e @ BuildError::Threads { .. } => self.err_at(
                Some(self.scene.key("threads")),
                Some("scene".into()),
                ErrorKind::Setup { message: e.to_string() },
            ),
        }
    }
}

/// A parsed pipeline file: the spec to build and its source for locating later errors.
#[derive(Debug)]
pub struct LoadedPipeline {
    pub spec: PipelineSpec,
    pub source: PipelineSource,
}

impl LoadedPipeline {
    /// Builds the pipeline; errors are located in the file.
    pub fn build(self, threads: Option<usize>) -> Result<(Pipeline, PipelineSource), PipelineFileError> {
        self.build_within(threads, None)
    }

    /// [`LoadedPipeline::build`] refused before allocating when the estimated peak memory exceeds
    /// `limit_bytes` (see [`Pipeline::build_within`]).
    pub fn build_within(
        self,
        threads: Option<usize>,
        limit_bytes: Option<u64>,
    ) -> Result<(Pipeline, PipelineSource), PipelineFileError> {
        let LoadedPipeline { spec, source } = self;
        match Pipeline::build_within(spec, threads, limit_bytes) {
            Ok(p) => Ok((p, source)),
            Err(e) => Err(source.locate(e)),
        }
    }
}

/// Reads and parses a pipeline file.
pub fn load(path: &Path) -> Result<LoadedPipeline, PipelineFileError> {
    let file = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| PipelineFileError {
        file: file.clone(),
        line: 0,
        column: 0,
        section: None,
        kind: ErrorKind::Io(e.to_string()),
    })?;
    parse(&file, &text)
}

/// The names between backticks in a serde message, in order.
/// serde's message for a nested value ends in lines "in `inner`", "in `outer`": folded into one line,
/// "... (in outer.inner)".
fn fold_nested(msg: &str) -> String {
    let mut lines = msg.lines().map(str::trim).filter(|l| !l.is_empty());
    let head = lines.next().unwrap_or_default().to_string();
    let path: Vec<&str> = lines.filter_map(|l| l.strip_prefix("in `").and_then(|r| r.strip_suffix('`'))).collect();
    if path.is_empty() {
        return head;
    }
    let dotted: Vec<&str> = path.into_iter().rev().collect();
    format!("{head} (in {})", dotted.join("."))
}

fn backticked(msg: &str) -> Vec<String> {
    msg.split('`').skip(1).step_by(2).map(str::to_string).collect()
}

/// Turns a serde message about a table into an error kind and the key it is about.
fn classify(msg: &str) -> (ErrorKind, Option<String>) {
    let names = backticked(msg);
    if msg.starts_with("unknown field") && !names.is_empty() {
        let key = names[0].clone();
        let expected: Vec<String> = names[1..].to_vec();
        let suggestion = nearest_name(&key, expected.iter().map(String::as_str)).map(str::to_string);
        (ErrorKind::UnknownKey { key: key.clone(), expected, suggestion }, Some(key))
    } else if msg.starts_with("missing field") && !names.is_empty() {
        (ErrorKind::MissingKey { key: names[0].clone() }, None)
    } else {
        (ErrorKind::InvalidValue { message: msg.trim().to_string() }, None)
    }
}

/// For a message without a key name, the key whose value the message quotes, if exactly one matches: a dotted
/// path (`height.peak_m`) for a key inside an inline table, so that the error points at the key's own line.
fn key_by_value(table: &toml::Table, msg: &str) -> Option<String> {
    fn leaves<'a>(t: &'a toml::Table, prefix: &str, out: &mut Vec<(String, &'a toml::Value)>) {
        for (k, v) in t {
            let name = format!("{prefix}{k}");
            match v {
                toml::Value::Table(inner) => leaves(inner, &format!("{name}."), out),
                _ => out.push((name, v)),
            }
        }
    }
    let mut all = Vec::new();
    leaves(table, "", &mut all);
    let unique = |hits: Vec<&String>| (hits.len() == 1).then(|| hits[0].clone());
    // An unknown variant names its value: the key holding that string.
    if msg.starts_with("unknown variant")
        && let Some(variant) = backticked(msg).first()
    {
        let holds = |v: &toml::Value| match v {
            toml::Value::String(x) => x == variant,
            toml::Value::Array(a) => a.iter().any(|v| v.as_str() == Some(variant.as_str())),
            _ => false,
        };
        if let Some(k) = unique(all.iter().filter(|(_, v)| holds(v)).map(|(k, _)| k).collect()) {
            return Some(k);
        }
    }
    unique(
        all.iter()
            .filter(|(_, v)| {
                let text = match v {
                    toml::Value::String(s) => format!("\"{s}\""),
                    other => other.to_string(),
                };
                msg.contains(&text)
            })
            .map(|(k, _)| k)
            .collect(),
    )
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Document {
    scene: SceneConfig,
    #[serde(default)]
    block: Vec<toml::Table>,
    #[serde(default)]
    stage: Vec<toml::Table>,
    /// Read by `volcano sweep` only (see [`crate::sweep`]).
    #[serde(default, rename = "sweep")]
    _sweep: Option<toml::Table>,
}

/// Parses pipeline text; `file` names it in errors.
pub fn parse(file: &str, text: &str) -> Result<LoadedPipeline, PipelineFileError> {
    let mut source = PipelineSource {
        file: file.to_string(),
        text: text.to_string(),
        scene: TableSpans::default(),
        blocks: Vec::new(),
        stages: Vec::new(),
        stage_labels: Vec::new(),
        block_labels: Vec::new(),
    };
    let doc = DeTable::parse(text)
        .map_err(|e| source.err_at(e.span(), None, ErrorKind::Syntax(e.message().trim().to_string())))?;
    let root = doc.get_ref();
    let array_spans = |name: &str| -> Vec<TableSpans> {
        root.get(name)
            .and_then(|v| v.get_ref().as_array())
            .map(|a| a.iter().map(TableSpans::new).collect())
            .unwrap_or_default()
    };
    source.blocks = array_spans("block");
    source.stages = array_spans("stage");
    if let Some((k, v)) = root.iter().find(|(k, _)| k.get_ref() == "scene") {
        source.scene = TableSpans::new(v);
        source.scene.header = k.span();
    }

    // The scene and the shape of the document, deserialized from text so toml locates errors itself.
    let document: Document = toml::from_str(text).map_err(|e| {
        let (kind, key) = classify(e.message());
        let span = match &key {
            Some(k) if root.iter().any(|(rk, _)| rk.get_ref() == k) => {
                root.iter().find(|(rk, _)| rk.get_ref() == k).map(|(rk, _)| rk.span())
            }
            Some(k) => Some(source.scene.key(k)),
            // A bad value inside an inline table (`time_step = { ... }`): toml points at the table, the key the
            // message quotes the value of is on its own line.
            None => toml::from_str::<toml::Table>(text)
                .ok()
                .and_then(|t| t.get("scene").and_then(|s| s.as_table()).and_then(|s| key_by_value(s, e.message())))
                .filter(|k| k.contains('.'))
                .map(|k| source.scene.key(&k))
                .or_else(|| e.span()),
        };
        let in_scene = span.as_ref().is_some_and(|s| {
            source.scene.header.start <= s.start
                && source.blocks.first().is_none_or(|b| s.start < b.header.start)
                && source.stages.first().is_none_or(|b| s.start < b.header.start)
        });
        source.err_at(span, in_scene.then(|| "scene".to_string()), kind)
    })?;

    // Blocks.
    let mut blocks: Vec<Box<dyn Block>> = Vec::new();
    for (i, table) in document.block.into_iter().enumerate() {
        let ty = table.get("type").and_then(|v| v.as_str()).unwrap_or("?").to_string();
        source.block_labels.push(format!("block {i} (type {ty})"));
        if !table.contains_key("type") {
            return Err(source.block_err(i, None, ErrorKind::MissingKey { key: "type".into() }));
        }
        let value = toml::Value::Table(table.clone());
        match value.try_into::<Box<dyn Block>>() {
            Ok(b) => blocks.push(b),
            Err(e) => {
                let msg = fold_nested(e.message());
                // An unknown variant is the block type only when it names the type; otherwise it is a value
                // inside the block (a height shape, say).
                if msg.starts_with("unknown variant") && backticked(&msg).first().is_some_and(|v| *v == ty) {
                    let names = backticked(&msg);
                    let known: Vec<String> = names[1..].to_vec();
                    let suggestion = nearest_name(&ty, known.iter().map(String::as_str)).map(str::to_string);
                    let kind = ErrorKind::UnknownType { what: "block", found: ty, known, suggestion };
                    return Err(source.block_err(i, Some("type"), kind));
                }
                let (kind, key) = classify(&msg);
                let key = key.or_else(|| key_by_value(&table, &msg));
                return Err(source.block_err(i, key.as_deref(), kind));
            }
        }
    }

    // Stages.
    let mut stages = Vec::new();
    for (i, mut table) in document.stage.into_iter().enumerate() {
        let ty = table.get("type").and_then(|v| v.as_str()).map(str::to_string);
        let name = match table.remove("name") {
            None => ty.clone().unwrap_or_else(|| format!("stage{i}")),
            Some(toml::Value::String(s)) => s,
            Some(other) => {
                source.stage_labels.push(format!("stage {i} (type {})", ty.as_deref().unwrap_or("?")));
                let kind = ErrorKind::InvalidValue { message: format!("`name` must be a string, not {other}") };
                return Err(source.stage_err(i, Some("name"), kind));
            }
        };
        source.stage_labels.push(format!("stage `{name}` (type {})", ty.as_deref().unwrap_or("?")));
        let after = match table.remove("after") {
            None => Vec::new(),
            Some(toml::Value::Array(a)) if a.iter().all(toml::Value::is_str) => {
                a.into_iter().filter_map(|v| v.as_str().map(str::to_string)).collect()
            }
            Some(other) => {
                let kind =
                    ErrorKind::InvalidValue { message: format!("`after` must be a list of stage names, not {other}") };
                return Err(source.stage_err(i, Some("after"), kind));
            }
        };
        let Some(ty) = ty else {
            return Err(source.stage_err(i, None, ErrorKind::MissingKey { key: "type".into() }));
        };
        if stage_info(&ty).is_none() {
            let known: Vec<String> = stage_infos().iter().map(|s| s.type_name.to_string()).collect();
            let suggestion = nearest_name(&ty, known.iter().map(String::as_str)).map(str::to_string);
            let kind = ErrorKind::UnknownType { what: "stage", found: ty, known, suggestion };
            return Err(source.stage_err(i, Some("type"), kind));
        }
        match toml::Value::Table(table.clone()).try_into::<Box<dyn Stage>>() {
            Ok(stage) => stages.push(StageEntry { name, after, stage }),
            Err(e) => {
                let msg = fold_nested(e.message());
                let (kind, key) = classify(&msg);
                let key = key.or_else(|| key_by_value(&table, &msg));
                return Err(source.stage_err(i, key.as_deref(), kind));
            }
        }
    }
    Ok(LoadedPipeline { spec: PipelineSpec { scene: document.scene, blocks, stages }, source })
}
