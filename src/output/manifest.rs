//! `manifest.json`: what a run read (with content hashes), what it was, how long
//! each stage took. Enough to tell whether two output dirs are comparable.

use std::path::Path;

use serde::de::{self, DeserializeSeed, MapAccess, SeqAccess, Visitor};
use serde::ser::{self, SerializeMap, SerializeSeq};
use serde::{Deserialize, Serialize, Serializer};
use serde_json::{Map, Value};

use super::{write_atomic, OutputError};

/// `I` lists the input files (role, path). They are hashed while the manifest
/// is written, one at a time: a plan of 10⁵ route files holds no list of
/// hashes (see [`Inputs`]).
#[derive(Serialize)]
#[serde(bound(serialize = "Inputs<I>: Serialize"))]
pub struct Manifest<I> {
    pub tool: &'static str,
    pub version: &'static str,
    /// The build (version + source digest, [`crate::BUILD`]): which sources
    /// computed these outputs; the journal's items are keyed by it.
    pub build: &'static str,
    pub pipeline: String,
    pub pipeline_file: String,
    pub started_unix_s: u64,
    pub wall_s: f64,
    pub jobs: usize,
    pub only: Vec<String>,
    /// Which shard of the plan this run computed (`--shard I/N`).
    pub shard: Option<ShardEntry>,
    pub items_total: usize,
    pub items_ok: usize,
    pub items_failed: usize,
    /// Items reused from the journal of an earlier run into this directory.
    pub items_reused: usize,
    pub valhalla_requests: u64,
    /// Restarts of the Valhalla server this run started, after it died.
    pub valhalla_restarts: u32,
    /// Where the features' elevations came from: `dem`, or `flat` (no DEM:
    /// grade 0 everywhere); absent without a features stage.
    pub elevation: Option<&'static str>,
    pub inputs: Inputs<I>,
    pub vehicles: Vec<VehicleEntry>,
    pub drivers: Vec<DriverEntry>,
    pub stages: Vec<StageTiming>,
    /// Batched driver-model inference, when the pipeline has a driver stage.
    pub inference: Option<InferenceEntry>,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct ShardEntry {
    pub index: usize,
    pub count: usize,
}

#[derive(Clone, Debug, Serialize)]
pub struct DriverEntry {
    pub id: String,
    pub model: Option<String>,
    pub model_sha256: Option<String>,
    /// `analytic`, `learned`, … (the model's `bev_batch.kind`).
    pub kind: Option<String>,
    /// The engine that ran it: `native` or `ort`.
    pub runtime: Option<String>,
    pub training: Option<String>,
}

#[derive(Clone, Debug, Serialize)]
pub struct InferenceEntry {
    pub windows: u64,
    pub calls: u64,
    pub intra_op_threads: usize,
    /// Inside ONNX Runtime, summed over drivers (which run side by side).
    pub model_s: f64,
    /// Wall time during which some model call was running.
    pub model_wall_s: f64,
    pub prep_s: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct InputHash {
    pub role: String,
    pub path: String,
    pub sha256: String,
    pub bytes: u64,
}

#[derive(Clone, Debug, Serialize)]
pub struct VehicleEntry {
    pub id: String,
    pub origin: String,
    /// Hash of the resolved parameters (after `set:` overrides).
    pub params_sha256: String,
}

#[derive(Clone, Debug, Serialize)]
pub struct StageTiming {
    pub id: String,
    #[serde(rename = "type")]
    pub type_name: String,
    /// Summed over items and workers (CPU-side time, not wall time).
    pub busy_s: f64,
}

pub use crate::digest::{hex, sha256_hex};

pub fn hash_file(role: &str, path: &Path) -> Result<InputHash, OutputError> {
    let bytes = std::fs::read(path).map_err(|source| OutputError::Io { path: path.to_path_buf(), source })?;
    Ok(InputHash { role: role.to_string(), path: path.display().to_string(), sha256: sha256_hex(&bytes), bytes: bytes.len() as u64 })
}

/// The manifest's `inputs`: each file (role, path) hashed when it is
/// serialized, so only one file's hash exists at a time.
pub struct Inputs<I>(pub I);

impl<'a, I: Iterator<Item = (&'a str, &'a Path)> + Clone> Serialize for Inputs<I> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut seq = s.serialize_seq(None)?;
        for (role, path) in self.0.clone() {
            let h = hash_file(role, path).map_err(|e| <S::Error as ser::Error>::custom(e.to_string()))?;
            seq.serialize_element(&h)?;
        }
        seq.end()
    }
}

/// A manifest as read back: every field but `inputs` (as JSON values), with
/// each entry of `inputs` handed to `on_input` as it is parsed, so reading
/// the manifest of a plan of 10⁵ routes holds none of them.
pub fn read(path: &Path, on_input: &mut dyn FnMut(InputHash)) -> Result<Map<String, Value>, String> {
    let f = std::fs::File::open(path).map_err(|e| format!("{}: {e} (not a finished run: the manifest is written last)", path.display()))?;
    let mut de = serde_json::Deserializer::from_reader(std::io::BufReader::new(f));
    ManifestSeed(on_input).deserialize(&mut de).map_err(|e| format!("{}: not a bev-batch manifest: {e}", path.display()))
}

struct ManifestSeed<'f>(&'f mut dyn FnMut(InputHash));

impl<'de> DeserializeSeed<'de> for ManifestSeed<'_> {
    type Value = Map<String, Value>;
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_map(self)
    }
}

impl<'de> Visitor<'de> for ManifestSeed<'_> {
    type Value = Map<String, Value>;
    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("a JSON object")
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
        let mut out = Map::new();
        while let Some(k) = map.next_key::<String>()? {
            if k == "inputs" {
                map.next_value_seed(EachInput(&mut *self.0))?;
            } else {
                let v = map.next_value::<Value>()?;
                out.insert(k, v);
            }
        }
        Ok(out)
    }
}

struct EachInput<'f>(&'f mut dyn FnMut(InputHash));

impl<'de> DeserializeSeed<'de> for EachInput<'_> {
    type Value = ();
    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<(), D::Error> {
        d.deserialize_seq(self)
    }
}

impl<'de> Visitor<'de> for EachInput<'_> {
    type Value = ();
    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("a list of inputs")
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<(), A::Error> {
        while let Some(h) = seq.next_element::<InputHash>()? {
            (self.0)(h);
        }
        Ok(())
    }
    // `inputs: null` (or any non-list) is tolerated as no inputs.
    fn visit_unit<E: de::Error>(self) -> Result<(), E> {
        Ok(())
    }
}

/// A read-back manifest (`head`, without `inputs`) written again with the
/// `inputs` of the manifest at `from`, copied entry by entry in its key
/// order (keys are sorted, as `serde_json` writes them).
pub struct WithInputsOf<'a> {
    pub head: &'a Map<String, Value>,
    pub from: &'a Path,
}

impl Serialize for WithInputsOf<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut map = s.serialize_map(None)?;
        let mut keys: Vec<&str> = self.head.keys().map(String::as_str).filter(|k| *k != "inputs").collect();
        let at = keys.partition_point(|k| *k < "inputs");
        keys.insert(at, "inputs");
        for k in keys {
            if k == "inputs" {
                map.serialize_entry(k, &CopiedInputs(self.from))?;
            } else {
                map.serialize_entry(k, &self.head[k])?;
            }
        }
        map.end()
    }
}

struct CopiedInputs<'a>(&'a Path);

impl Serialize for CopiedInputs<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut seq = s.serialize_seq(None)?;
        let mut err: Option<S::Error> = None;
        read(self.0, &mut |h| {
            if err.is_none() {
                // As a JSON value (sorted keys), as merge has always written it.
                let v = serde_json::to_value(&h).unwrap_or(Value::Null);
                if let Err(e) = seq.serialize_element(&v) {
                    err = Some(e);
                }
            }
        })
        .map_err(<S::Error as ser::Error>::custom)?;
        match err {
            Some(e) => Err(e),
            None => seq.end(),
        }
    }
}

/// Write `m` (any of the manifest shapes above) as pretty JSON, atomically.
/// An input file that cannot be read fails the write, naming the file.
pub fn write(path: &Path, m: &impl Serialize) -> Result<(), OutputError> {
    write_atomic(path, |f| {
        use std::io::Write;
        let mut w = std::io::BufWriter::new(f);
        serde_json::to_writer_pretty(&mut w, m)
            .map_err(|e| OutputError::Io { path: path.to_path_buf(), source: std::io::Error::other(e.to_string()) })?;
        w.flush().map_err(|source| OutputError::Io { path: path.to_path_buf(), source })
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inputs_are_hashed_while_writing_and_streamed_when_reading() {
        let t = tempfile::tempdir().unwrap();
        let files: Vec<(String, std::path::PathBuf)> = (0..3)
            .map(|i| {
                let p = t.path().join(format!("r{i}.csv"));
                std::fs::write(&p, format!("route {i}")).unwrap();
                (if i == 0 { "pipeline".to_string() } else { "route".to_string() }, p)
            })
            .collect();
        #[derive(Serialize)]
        #[serde(bound(serialize = "Inputs<I>: Serialize"))]
        struct Small<I> {
            pipeline: &'static str,
            inputs: Inputs<I>,
            zeta: u32,
        }
        let m = Small { pipeline: "p", inputs: Inputs(files.iter().map(|(r, p)| (r.as_str(), p.as_path()))), zeta: 7 };
        let path = t.path().join("manifest.json");
        write(&path, &m).unwrap();
        let whole: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        assert_eq!(whole["inputs"][2]["sha256"], sha256_hex(b"route 2"));
        assert_eq!(whole["inputs"][1]["bytes"], 7);

        let mut seen = Vec::new();
        let head = read(&path, &mut |h| seen.push((h.role, h.sha256))).unwrap();
        assert!(!head.contains_key("inputs"), "the head is read without the inputs list");
        assert_eq!((head["pipeline"].as_str(), head["zeta"].as_u64()), (Some("p"), Some(7)));
        assert_eq!(seen.len(), 3);
        assert_eq!(seen[0], ("pipeline".to_string(), sha256_hex(b"route 0")));

        // Written again with the inputs copied: the same JSON as the
        // whole manifest serialized as one value (sorted keys).
        let copy = t.path().join("copy.json");
        write(&copy, &WithInputsOf { head: &head, from: &path }).unwrap();
        assert_eq!(std::fs::read_to_string(&copy).unwrap(), serde_json::to_string_pretty(&whole).unwrap());

        // An input that disappeared fails the write, naming it; a file that
        // is not a manifest is an error naming it.
        std::fs::remove_file(&files[1].1).unwrap();
        let m = Small { pipeline: "p", inputs: Inputs(files.iter().map(|(r, p)| (r.as_str(), p.as_path()))), zeta: 7 };
        let err = write(&t.path().join("m2.json"), &m).unwrap_err().to_string();
        assert!(err.contains("r1.csv"), "{err}");
        std::fs::write(t.path().join("bad.json"), "[1, 2]").unwrap();
        let err = read(&t.path().join("bad.json"), &mut |_| {}).unwrap_err();
        assert!(err.contains("bad.json") && err.contains("not a bev-batch manifest"), "{err}");
    }
}
