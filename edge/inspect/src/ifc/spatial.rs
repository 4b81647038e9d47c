//! Which building storey holds an element: `IfcRelContainedInSpatialStructure` (element →
//! structure) and, for parts and for structures below a storey, the `IfcRelAggregates` /
//! `IfcRelNests` parent chain (flight → stair → storey, plate → curtain wall → storey,
//! space → storey).

use ifc_lite_core::EntityDecoder;
use std::collections::{HashMap, HashSet};

/// At most this many hops from an element to its storey (relationship cycles end earlier).
const MAX_HOPS: usize = 64;

/// The relationships the storey walk follows, gathered during the scan.
#[derive(Debug, Default)]
pub(crate) struct Spatial {
    /// Element → the spatial structure containing it.
    contained_in: HashMap<u32, u32>,
    /// Part → whole (`IfcRelAggregates`), the first relation wins.
    aggregated_by: HashMap<u32, u32>,
    /// Nested object → host (`IfcRelNests`), used after the aggregates.
    nested_in: HashMap<u32, u32>,
    /// Storey id → name.
    storeys: HashMap<u32, String>,
}

impl Spatial {
    /// Reads one `IfcRelContainedInSpatialStructure` (RelatedElements at 4, RelatingStructure at 5).
    pub(crate) fn add_containment(&mut self, rel: u32, decoder: &mut EntityDecoder) {
        let Ok(e) = decoder.decode_by_id(rel) else {
            return;
        };
        let (Some(children), Some(structure)) = (e.get_refs(4), e.get_ref(5)) else {
            return;
        };
        for c in children {
            self.contained_in.entry(c).or_insert(structure);
        }
    }

    /// Reads one `IfcRelAggregates` or `IfcRelNests` (RelatingObject at 4, RelatedObjects at 5).
    pub(crate) fn add_decomposition(&mut self, rel: u32, nests: bool, decoder: &mut EntityDecoder) {
        let Ok(e) = decoder.decode_by_id(rel) else {
            return;
        };
        let (Some(whole), Some(parts)) = (e.get_ref(4), e.get_refs(5)) else {
            return;
        };
        let map = if nests {
            &mut self.nested_in
        } else {
            &mut self.aggregated_by
        };
        for p in parts {
            map.entry(p).or_insert(whole);
        }
    }

    /// Records a storey and its name (Name, else LongName, else `#id`).
    pub(crate) fn add_storey(&mut self, id: u32, decoder: &mut EntityDecoder) {
        let name = decoder
            .decode_by_id(id)
            .ok()
            .and_then(|e| {
                [2usize, 7].into_iter().find_map(|i| {
                    e.get_string(i)
                        .filter(|s| !s.is_empty())
                        .map(str::to_string)
                })
            })
            .unwrap_or_else(|| format!("#{id}"));
        self.storeys.insert(id, name);
    }

    /// The storey holding `element`, if the relationships lead to one.
    pub(crate) fn storey_of(&self, element: u32) -> Option<String> {
        let mut seen = HashSet::new();
        let mut cur = element;
        for _ in 0..MAX_HOPS {
            if let Some(name) = self.storeys.get(&cur) {
                return Some(name.clone());
            }
            if !seen.insert(cur) {
                return None;
            }
            cur = *self
                .contained_in
                .get(&cur)
                .or_else(|| self.aggregated_by.get(&cur))
                .or_else(|| self.nested_in.get(&cur))?;
        }
        None
    }
}
