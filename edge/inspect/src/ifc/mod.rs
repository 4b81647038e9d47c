//! IFC file → [`Model`]: per-element meshes with placements, units and openings (through
//! `ifc-lite-geometry`), plus GlobalId, class, name and containing storey.

use crate::model::Model;
use std::fmt;
use std::path::Path;

/// Why a file could not be loaded.
#[derive(Debug, Clone, PartialEq)]
pub struct IfcError {
    /// File name.
    pub file: String,
    /// STEP instance the problem is at, when known.
    pub entity: Option<u32>,
    /// What was wrong.
    pub message: String,
}

impl fmt::Display for IfcError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.entity {
            Some(id) => write!(f, "{}: #{id}: {}", self.file, self.message),
            None => write!(f, "{}: {}", self.file, self.message),
        }
    }
}

impl std::error::Error for IfcError {}

/// Loads an IFC file.
pub fn load(path: &Path) -> Result<Model, IfcError> {
    let name = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|e| IfcError {
        file: name.clone(),
        entity: None,
        message: format!("cannot read: {e}"),
    })?;
    load_bytes(&bytes, &name)
}

/// Loads IFC (STEP physical file) bytes; `name` is used in messages and [`Model::source`].
pub fn load_bytes(bytes: &[u8], name: &str) -> Result<Model, IfcError> {
    let _ = (bytes, name);
    todo!("ifc loader")
}
