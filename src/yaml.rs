//! YAML documents with source positions, and the configuration errors that
//! point into them (file, line, column).
//!
//! serde gives us typed structs but no positions, and it stops at the first
//! error. We want *every* error of a pipeline file at once, each with
//! `file:line:column`. So a document is parsed twice: once by yaml-rust2 into a
//! map from node path to position, once by serde_norway into a `Value`; each
//! section is then deserialized on its own (through `serde_path_to_error`) and
//! the failing path is looked up in the position map.

use std::collections::HashMap;
use std::fmt;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde_norway::Value;
use yaml_rust2::parser::{Event, MarkedEventReceiver, Parser};
use yaml_rust2::scanner::Marker;

/// One segment of a path into a YAML document.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub enum Seg {
    Key(String),
    Index(usize),
}

/// A path into a YAML document, e.g. `stages[2].after[0]`.
#[derive(Clone, Debug, Default, PartialEq, Eq, Hash)]
pub struct NodePath(pub Vec<Seg>);

impl NodePath {
    pub fn root() -> Self {
        NodePath(Vec::new())
    }
    pub fn key(&self, k: &str) -> Self {
        let mut p = self.clone();
        p.0.push(Seg::Key(k.to_string()));
        p
    }
    pub fn index(&self, i: usize) -> Self {
        let mut p = self.clone();
        p.0.push(Seg::Index(i));
        p
    }
    fn parent(&self) -> Option<Self> {
        if self.0.is_empty() {
            None
        } else {
            Some(NodePath(self.0[..self.0.len() - 1].to_vec()))
        }
    }
}

impl fmt::Display for NodePath {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.0.is_empty() {
            return write!(f, "(document)");
        }
        for (i, s) in self.0.iter().enumerate() {
            match s {
                Seg::Key(k) if i == 0 => write!(f, "{k}")?,
                Seg::Key(k) => write!(f, ".{k}")?,
                Seg::Index(n) => write!(f, "[{n}]")?,
            }
        }
        Ok(())
    }
}

/// A parsed YAML file: its text, its value and where each node stands.
pub struct YamlDoc {
    pub file: PathBuf,
    pub value: Value,
    /// Position of each node's value (for containers: of its key or first key).
    spans: HashMap<NodePath, (usize, usize)>,
    /// Position of the key of each mapping entry.
    key_spans: HashMap<NodePath, (usize, usize)>,
}

impl YamlDoc {
    /// Parse `text` (read from `file`). A syntax error is returned with its position.
    pub fn parse(file: &Path, text: &str) -> Result<YamlDoc, ConfigError> {
        // libyaml (inside serde_norway) words syntax errors best: try it first.
        let value: Value = match serde_norway::from_str(text) {
            Ok(v) => v,
            Err(e) => {
                let (line, col) = e.location().map(|l| (l.line(), l.column())).unwrap_or((1, 1));
                let msg = e.to_string();
                let msg = msg.replacen(&format!(" at line {line} column {col}"), "", 1);
                return Err(ConfigError::new(Location::at(file, line, col), format!("YAML syntax error: {msg}")));
            }
        };
        let mut recv = SpanRecorder::default();
        let mut parser = Parser::new_from_str(text);
        if let Err(e) = parser.load(&mut recv, false) {
            let m = e.marker();
            return Err(ConfigError::new(Location::at(file, m.line(), m.col() + 1), format!("YAML syntax error: {}", e.info())));
        }
        Ok(YamlDoc { file: file.to_path_buf(), value, spans: recv.spans, key_spans: recv.key_spans })
    }

    /// Read and parse a file.
    pub fn load(file: &Path) -> Result<YamlDoc, ConfigError> {
        let text = std::fs::read_to_string(file).map_err(|e| ConfigError::new(Location::file(file), format!("cannot read file: {e}")))?;
        Self::parse(file, &text)
    }

    /// The position of `path`, or of its nearest ancestor that exists.
    pub fn locate(&self, path: &NodePath) -> Location {
        let mut p = Some(path.clone());
        while let Some(cur) = p {
            if let Some(&(line, col)) = self.spans.get(&cur) {
                return Location::at(&self.file, line, col);
            }
            p = cur.parent();
        }
        Location::at(&self.file, 1, 1)
    }

    /// The position of the key of `path` (for errors about the key itself).
    pub fn locate_key(&self, path: &NodePath) -> Location {
        match self.key_spans.get(path) {
            Some(&(line, col)) => Location::at(&self.file, line, col),
            None => self.locate(path),
        }
    }

    /// An error about the key at `path` (unknown or misplaced key).
    pub fn key_error(&self, path: &NodePath, message: impl Into<String>) -> ConfigError {
        ConfigError::new(self.locate_key(path), format!("{path}: {}", message.into()))
    }

    /// An error at `path`.
    pub fn error(&self, path: &NodePath, message: impl Into<String>) -> ConfigError {
        ConfigError::new(self.locate(path), format!("{path}: {}", message.into()))
    }

    /// The node at `path`, if any.
    pub fn get(&self, path: &NodePath) -> Option<&Value> {
        let mut v = &self.value;
        for s in &path.0 {
            v = match s {
                Seg::Key(k) => v.as_mapping()?.get(k.as_str())?,
                Seg::Index(i) => v.as_sequence()?.get(*i)?,
            };
        }
        Some(v)
    }

    /// Deserialize `value` (found at `base`) into `T`, locating any error.
    pub fn deserialize<T: DeserializeOwned>(&self, value: &Value, base: &NodePath) -> Result<T, ConfigError> {
        deserialize_at(self, value.clone(), base)
    }
}

/// Deserialize with path tracking and map the failing path to a position.
pub fn deserialize_at<T: DeserializeOwned>(doc: &YamlDoc, value: Value, base: &NodePath) -> Result<T, ConfigError> {
    deserialize_with_path(doc, value, base).map_err(|(path, msg)| {
        if msg.starts_with("unknown field") {
            doc.key_error(&path, msg)
        } else {
            doc.error(&path, msg)
        }
    })
}

/// Deserialize with path tracking; an error comes back with the path of the
/// offending node (refined to the unknown key when serde names one).
pub fn deserialize_with_path<T: DeserializeOwned>(doc: &YamlDoc, value: Value, base: &NodePath) -> Result<T, (NodePath, String)> {
    serde_path_to_error::deserialize(value).map_err(|err| {
        let mut path = base.clone();
        for seg in err.path().iter() {
            match seg {
                serde_path_to_error::Segment::Seq { index } => path.0.push(Seg::Index(*index)),
                serde_path_to_error::Segment::Map { key } => path.0.push(Seg::Key(key.clone())),
                serde_path_to_error::Segment::Enum { .. } | serde_path_to_error::Segment::Unknown => {}
            }
        }
        let msg = err.into_inner().to_string();
        if let Some(field) = backticked_after(&msg, "unknown field `") {
            let p = path.key(field);
            if doc.key_spans.contains_key(&p) {
                path = p;
            }
        }
        (path, msg)
    })
}

fn backticked_after<'a>(msg: &'a str, prefix: &str) -> Option<&'a str> {
    let start = msg.find(prefix)? + prefix.len();
    let end = msg[start..].find('`')?;
    Some(&msg[start..start + end])
}

enum Frame {
    Map { path: NodePath, key: Option<String>, first: bool },
    Seq { path: NodePath, next: usize },
}

/// Records the position of every node, keyed by its path.
#[derive(Default)]
struct SpanRecorder {
    stack: Vec<Frame>,
    spans: HashMap<NodePath, (usize, usize)>,
    key_spans: HashMap<NodePath, (usize, usize)>,
    /// Paths whose position came from a MappingStart marker, which yaml-rust2
    /// puts at the first `:`; the first key's position replaces it.
    provisional: std::collections::HashSet<NodePath>,
}

impl SpanRecorder {
    /// The path of the node that starts now, or `None` when the event is a map key.
    fn node_path(&self) -> Option<NodePath> {
        match self.stack.last() {
            None => Some(NodePath::root()),
            Some(Frame::Map { key: None, .. }) => None,
            Some(Frame::Map { path, key: Some(k), .. }) => Some(path.key(k)),
            Some(Frame::Seq { path, next }) => Some(path.index(*next)),
        }
    }

    /// A value has been completed: the parent moves on.
    fn finish_value(&mut self) {
        match self.stack.last_mut() {
            Some(Frame::Map { key, .. }) => *key = None,
            Some(Frame::Seq { next, .. }) => *next += 1,
            None => {}
        }
    }

    fn mark(m: &Marker) -> (usize, usize) {
        (m.line(), m.col() + 1)
    }
}

impl MarkedEventReceiver for SpanRecorder {
    fn on_event(&mut self, ev: Event, m: Marker) {
        match ev {
            Event::Scalar(s, ..) => match self.node_path() {
                None => {
                    if let Some(Frame::Map { path, key, first }) = self.stack.last_mut() {
                        let pos = Self::mark(&m);
                        if *first && self.provisional.remove(path) {
                            self.spans.insert(path.clone(), pos);
                        }
                        *first = false;
                        self.spans.insert(path.key(&s), pos);
                        self.key_spans.insert(path.key(&s), pos);
                        *key = Some(s);
                    }
                }
                Some(p) => {
                    // Scalars point at their value; containers keep their key's position.
                    self.spans.insert(p, Self::mark(&m));
                    self.finish_value();
                }
            },
            Event::Alias(_) if self.node_path().is_some() => self.finish_value(),
            Event::Alias(_) => {}
            Event::MappingStart(..) | Event::SequenceStart(..) => {
                let p = self.node_path().unwrap_or_default();
                let is_map = matches!(ev, Event::MappingStart(..));
                if !self.spans.contains_key(&p) {
                    self.spans.insert(p.clone(), Self::mark(&m));
                    if is_map {
                        self.provisional.insert(p.clone());
                    }
                }
                self.stack.push(if is_map { Frame::Map { path: p, key: None, first: true } } else { Frame::Seq { path: p, next: 0 } });
            }
            Event::MappingEnd | Event::SequenceEnd => {
                self.stack.pop();
                self.finish_value();
            }
            _ => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn positions_of_nested_nodes() {
        let text = "a: 1\nlist:\n  - x: 2\n    y: [3, 4]\n  - z\n";
        let doc = YamlDoc::parse(Path::new("t.yaml"), text).unwrap();
        let loc = |p: NodePath| {
            let l = doc.locate(&p);
            (l.line, l.column)
        };
        assert_eq!(loc(NodePath::root().key("a")), (Some(1), Some(4)));
        assert_eq!(loc(NodePath::root().key("list").index(0).key("x")), (Some(3), Some(8)));
        assert_eq!(loc(NodePath::root().key("list").index(0).key("y").index(1)), (Some(4), Some(12)));
        assert_eq!(loc(NodePath::root().key("list").index(1)), (Some(5), Some(5)));
        // A missing node falls back to its parent.
        assert_eq!(loc(NodePath::root().key("list").index(0).key("nope")), (Some(3), Some(5)));
    }

    #[test]
    fn syntax_error_has_position() {
        let err = YamlDoc::parse(Path::new("t.yaml"), "a: [1, 2\nb: 3\n").err().unwrap();
        assert!(err.location.line.is_some(), "{err}");
    }
}

/// Where in which file a problem is.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Location {
    pub file: PathBuf,
    pub line: Option<usize>,
    pub column: Option<usize>,
}

impl Location {
    pub fn file(file: &Path) -> Self {
        Location { file: file.to_path_buf(), line: None, column: None }
    }
    pub fn at(file: &Path, line: usize, column: usize) -> Self {
        Location { file: file.to_path_buf(), line: Some(line), column: Some(column) }
    }
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file.display())?;
        if let Some(l) = self.line {
            write!(f, ":{l}")?;
            if let Some(c) = self.column {
                write!(f, ":{c}")?;
            }
        }
        Ok(())
    }
}

/// One configuration problem.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ConfigError {
    pub location: Location,
    pub message: String,
}

impl ConfigError {
    pub fn new(location: Location, message: impl Into<String>) -> Self {
        ConfigError { location, message: message.into() }
    }
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.location, self.message)
    }
}

/// Every problem found in a pipeline, in file order.
#[derive(Clone, Debug, thiserror::Error)]
pub struct ConfigErrors(pub Vec<ConfigError>);

impl fmt::Display for ConfigErrors {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, e) in self.0.iter().enumerate() {
            if i > 0 {
                writeln!(f)?;
            }
            write!(f, "error: {e}")?;
        }
        Ok(())
    }
}

impl From<ConfigError> for ConfigErrors {
    fn from(e: ConfigError) -> Self {
        ConfigErrors(vec![e])
    }
}
