//! RFC 6962 / RFC 9162 Merkle tree over SHA-256.
//!
//! * leaf hash  = SHA-256(0x00 || leaf data)
//! * node hash  = SHA-256(0x01 || left || right)
//! * empty root = SHA-256("")
//!
//! The tree of `n` leaves splits at `k`, the largest power of two smaller than `n`. The proof
//! generators follow RFC 9162 §2.1.3.1 and §2.1.4.1; the verifiers follow §2.1.3.2 and §2.1.4.2
//! with the exact acceptance rules of the transparency-dev/merkle Go reference (`proof` package):
//! a consistency proof from size 0 is rejected, equal sizes need an empty proof and equal roots,
//! and every proof must have exactly the expected number of hashes.
//!
//! [`Frontier`] is the incremental form (the compact range `[0, n)`): it stores one subtree hash
//! per set bit of `n`, so appending and computing the root take O(log n) with no leaf storage.

use sha2::{Digest, Sha256};
use thiserror::Error;

/// Length of every hash in the tree.
pub const HASH_LEN: usize = 32;
/// A SHA-256 hash.
pub type Hash = [u8; HASH_LEN];

/// Why a Merkle proof or a persisted frontier was rejected.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[non_exhaustive]
pub enum MerkleError {
    /// The leaf index is not below the tree size.
    #[error("leaf index {index} is not below tree size {size}")]
    IndexOutOfRange {
        /// Leaf index.
        index: u64,
        /// Tree size.
        size: u64,
    },
    /// The proof has the wrong number of hashes for the given sizes/index.
    #[error("proof has {got} hashes, expected {want}")]
    WrongProofSize {
        /// Hashes supplied.
        got: usize,
        /// Hashes required.
        want: usize,
    },
    /// The root computed from the proof differs from the expected (new) root.
    #[error("computed root does not match the expected root")]
    RootMismatch,
    /// The consistency proof does not reproduce the old root (`root1`).
    #[error("consistency proof does not match the old root")]
    OldRootMismatch,
    /// The second tree is smaller than the first.
    #[error("tree size {size2} is smaller than {size1}")]
    SizeDecreased {
        /// Old size.
        size1: u64,
        /// New size.
        size2: u64,
    },
    /// A consistency proof from the empty tree was requested or supplied; it is meaningless.
    #[error("consistency proof from the empty tree is meaningless")]
    EmptyTreeConsistency,
    /// The sizes are equal but the proof is not empty.
    #[error("sizes are equal but the proof is not empty")]
    NonEmptyProofForEqualSizes,
    /// The sizes differ but the proof is empty.
    #[error("sizes differ but the proof is empty")]
    EmptyProof,
    /// The tree already holds `u64::MAX` leaves.
    #[error("tree is full")]
    TreeFull,
    /// A persisted [`Frontier`] encoding is malformed.
    #[error("invalid frontier encoding: {reason}")]
    InvalidFrontier {
        /// What is wrong.
        reason: &'static str,
    },
}

impl MerkleError {
    /// Stable machine-readable snake_case code.
    pub fn code(&self) -> &'static str {
        match self {
            Self::IndexOutOfRange { .. } => "index_out_of_range",
            Self::WrongProofSize { .. } => "wrong_proof_size",
            Self::RootMismatch => "root_mismatch",
            Self::OldRootMismatch => "old_root_mismatch",
            Self::SizeDecreased { .. } => "size_decreased",
            Self::EmptyTreeConsistency => "empty_tree_consistency",
            Self::NonEmptyProofForEqualSizes => "non_empty_proof_for_equal_sizes",
            Self::EmptyProof => "empty_proof",
            Self::TreeFull => "tree_full",
            Self::InvalidFrontier { .. } => "invalid_frontier",
        }
    }
}

/// Leaf hash: SHA-256(0x00 || data).
pub fn leaf_hash(data: &[u8]) -> Hash {
    let mut h = Sha256::new();
    h.update([0x00]);
    h.update(data);
    h.finalize().into()
}

/// Interior node hash: SHA-256(0x01 || left || right).
pub fn node_hash(left: &Hash, right: &Hash) -> Hash {
    let mut h = Sha256::new();
    h.update([0x01]);
    h.update(left);
    h.update(right);
    h.finalize().into()
}

/// Root of the empty tree: SHA-256 of the empty string.
pub fn empty_root() -> Hash {
    Sha256::digest([]).into()
}

/// Largest power of two strictly smaller than `n` (requires `n >= 2`).
fn split_point(n: usize) -> usize {
    n.next_power_of_two() >> 1
}

/// Merkle tree hash (MTH) of a list of leaf *hashes*.
pub fn root(leaves: &[Hash]) -> Hash {
    match leaves.len() {
        0 => empty_root(),
        1 => leaves[0],
        n => {
            let k = split_point(n);
            node_hash(&root(&leaves[..k]), &root(&leaves[k..]))
        }
    }
}

/// Inclusion proof (audit path) for the leaf at `index` in the tree made of `leaves`
/// (RFC 9162 §2.1.3.1), ordered from the leaf upwards.
pub fn inclusion_proof(leaves: &[Hash], index: u64) -> Result<Vec<Hash>, MerkleError> {
    let size = leaves.len() as u64;
    let idx = usize::try_from(index)
        .ok()
        .filter(|&i| i < leaves.len())
        .ok_or(MerkleError::IndexOutOfRange { index, size })?;
    let mut proof = Vec::new();
    path(idx, leaves, &mut proof);
    Ok(proof)
}

fn path(m: usize, d: &[Hash], out: &mut Vec<Hash>) {
    if d.len() <= 1 {
        return;
    }
    let k = split_point(d.len());
    if m < k {
        path(m, &d[..k], out);
        out.push(root(&d[k..]));
    } else {
        path(m - k, &d[k..], out);
        out.push(root(&d[..k]));
    }
}

/// Consistency proof from the first `m` leaves to the whole of `leaves` (RFC 9162 §2.1.4.1).
/// Requires `0 < m <= leaves.len()`; for `m == leaves.len()` the proof is empty.
pub fn consistency_proof(leaves: &[Hash], m: u64) -> Result<Vec<Hash>, MerkleError> {
    let size2 = leaves.len() as u64;
    if m == 0 {
        return Err(MerkleError::EmptyTreeConsistency);
    }
    let m_idx = usize::try_from(m)
        .ok()
        .filter(|&v| v <= leaves.len())
        .ok_or(MerkleError::SizeDecreased { size1: m, size2 })?;
    let mut proof = Vec::new();
    subproof(m_idx, leaves, true, &mut proof);
    Ok(proof)
}

fn subproof(m: usize, d: &[Hash], complete: bool, out: &mut Vec<Hash>) {
    let n = d.len();
    if m == n {
        if !complete {
            out.push(root(d));
        }
        return;
    }
    let k = split_point(n);
    if m <= k {
        subproof(m, &d[..k], complete, out);
        out.push(root(&d[k..]));
    } else {
        subproof(m - k, &d[k..], false, out);
        out.push(root(&d[..k]));
    }
}

/// Number of bits needed to represent `x` (Go's `bits.Len64`).
fn bit_len(x: u64) -> usize {
    (u64::BITS - x.leading_zeros()) as usize
}

/// Split an inclusion proof for `index` in a tree of `size` into (inner, border) lengths.
fn decomp_incl_proof(index: u64, size: u64) -> (usize, usize) {
    let inner = bit_len(index ^ size.saturating_sub(1));
    let border = index.checked_shr(inner as u32).unwrap_or(0).count_ones() as usize;
    (inner, border)
}

fn bit(x: u64, i: usize) -> bool {
    (x.checked_shr(i as u32).unwrap_or(0) & 1) == 1
}

fn chain_inner(seed: Hash, proof: &[Hash], index: u64) -> Hash {
    proof.iter().enumerate().fold(seed, |acc, (i, h)| {
        if bit(index, i) {
            node_hash(h, &acc)
        } else {
            node_hash(&acc, h)
        }
    })
}

fn chain_inner_right(seed: Hash, proof: &[Hash], index: u64) -> Hash {
    proof.iter().enumerate().fold(seed, |acc, (i, h)| {
        if bit(index, i) {
            node_hash(h, &acc)
        } else {
            acc
        }
    })
}

fn chain_border_right(seed: Hash, proof: &[Hash]) -> Hash {
    proof.iter().fold(seed, |acc, h| node_hash(h, &acc))
}

/// Root implied by an inclusion proof for `leaf_hash` at `index` in a tree of `size`.
pub fn root_from_inclusion_proof(
    index: u64,
    size: u64,
    leaf_hash: &Hash,
    proof: &[Hash],
) -> Result<Hash, MerkleError> {
    if index >= size {
        return Err(MerkleError::IndexOutOfRange { index, size });
    }
    let (inner, border) = decomp_incl_proof(index, size);
    let want = inner + border;
    if proof.len() != want {
        return Err(MerkleError::WrongProofSize {
            got: proof.len(),
            want,
        });
    }
    let (inner_part, border_part) = proof.split_at(inner);
    let res = chain_inner(*leaf_hash, inner_part, index);
    Ok(chain_border_right(res, border_part))
}

/// Verify that `leaf_hash` is the leaf at `index` of the tree of `size` leaves with `root`
/// (RFC 9162 §2.1.3.2).
pub fn verify_inclusion(
    index: u64,
    size: u64,
    leaf_hash: &Hash,
    proof: &[Hash],
    root: &Hash,
) -> Result<(), MerkleError> {
    let calc = root_from_inclusion_proof(index, size, leaf_hash, proof)?;
    if &calc == root {
        Ok(())
    } else {
        Err(MerkleError::RootMismatch)
    }
}

/// Verify that the tree of `size2` leaves with `root2` extends the tree of `size1` leaves with
/// `root1` (RFC 9162 §2.1.4.2). `size1 == 0` is rejected; equal sizes need an empty proof and
/// equal roots.
pub fn verify_consistency(
    size1: u64,
    size2: u64,
    root1: &Hash,
    root2: &Hash,
    proof: &[Hash],
) -> Result<(), MerkleError> {
    if size2 < size1 {
        return Err(MerkleError::SizeDecreased { size1, size2 });
    }
    if size1 == 0 {
        return Err(MerkleError::EmptyTreeConsistency);
    }
    if size1 == size2 {
        if !proof.is_empty() {
            return Err(MerkleError::NonEmptyProofForEqualSizes);
        }
        return if root1 == root2 {
            Ok(())
        } else {
            Err(MerkleError::RootMismatch)
        };
    }
    let (first, rest) = proof.split_first().ok_or(MerkleError::EmptyProof)?;

    let (inner, border) = decomp_incl_proof(size1 - 1, size2);
    let shift = size1.trailing_zeros() as usize;
    // shift < inner whenever size1 < size2; checked anyway so no input can underflow.
    let inner = inner
        .checked_sub(shift)
        .ok_or(MerkleError::WrongProofSize {
            got: proof.len(),
            want: 0,
        })?;
    // The proof starts with the hash of the subtree of size 2^shift containing leaf size1-1,
    // unless size1 is that very power of two, whose hash is root1.
    let (seed, tail) = if size1.is_power_of_two() {
        (*root1, proof)
    } else {
        (*first, rest)
    };
    let want = proof.len() - tail.len() + inner + border;
    if proof.len() != want {
        return Err(MerkleError::WrongProofSize {
            got: proof.len(),
            want,
        });
    }
    let (inner_part, border_part) = tail.split_at(inner);
    let mask = (size1 - 1) >> shift;

    let hash1 = chain_border_right(chain_inner_right(seed, inner_part, mask), border_part);
    if &hash1 != root1 {
        return Err(MerkleError::OldRootMismatch);
    }
    let hash2 = chain_border_right(chain_inner(seed, inner_part, mask), border_part);
    if &hash2 != root2 {
        return Err(MerkleError::RootMismatch);
    }
    Ok(())
}

/// Version byte of the [`Frontier::to_bytes`] encoding.
pub const FRONTIER_VERSION: u8 = 1;
/// Largest valid [`Frontier::to_bytes`] encoding: version, size, 64 hashes.
pub const FRONTIER_MAX_LEN: usize = 1 + 8 + 64 * HASH_LEN;

/// Incremental Merkle tree state: the compact range `[0, size)`.
///
/// Holds the roots of the perfect subtrees that make up the tree, one per set bit of `size`,
/// from the largest (leftmost) to the smallest (rightmost).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Frontier {
    size: u64,
    nodes: Vec<Hash>,
}

impl Frontier {
    /// The empty tree.
    pub fn new() -> Self {
        Self::default()
    }

    /// Build by pushing every leaf hash in order.
    pub fn from_leaves(leaves: &[Hash]) -> Result<Self, MerkleError> {
        let mut f = Self::new();
        for l in leaves {
            f.push(*l)?;
        }
        Ok(f)
    }

    /// Append a leaf *hash* (see [`leaf_hash`]).
    pub fn push(&mut self, leaf: Hash) -> Result<(), MerkleError> {
        let new_size = self.size.checked_add(1).ok_or(MerkleError::TreeFull)?;
        let mut acc = leaf;
        let mut s = self.size;
        while s & 1 == 1 {
            match self.nodes.pop() {
                Some(left) => acc = node_hash(&left, &acc),
                None => return Err(MerkleError::InvalidFrontier { reason: "corrupt" }),
            }
            s >>= 1;
        }
        self.nodes.push(acc);
        self.size = new_size;
        Ok(())
    }

    /// Number of leaves.
    pub fn size(&self) -> u64 {
        self.size
    }

    /// Subtree roots, largest (leftmost) first.
    pub fn nodes(&self) -> &[Hash] {
        &self.nodes
    }

    /// Merkle tree hash of the leaves pushed so far (equals [`root`] over them).
    pub fn root(&self) -> Hash {
        let mut it = self.nodes.iter().rev();
        match it.next() {
            None => empty_root(),
            Some(last) => it.fold(*last, |acc, left| node_hash(left, &acc)),
        }
    }

    /// Persistent encoding: `version (0x01) || size (u64 big-endian) || nodes`, where nodes are
    /// `popcount(size)` 32-byte hashes, largest subtree first.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(9 + self.nodes.len() * HASH_LEN);
        out.push(FRONTIER_VERSION);
        out.extend_from_slice(&self.size.to_be_bytes());
        for n in &self.nodes {
            out.extend_from_slice(n);
        }
        out
    }

    /// Decode [`to_bytes`](Frontier::to_bytes) output; the length must match the size exactly.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, MerkleError> {
        if bytes.len() > FRONTIER_MAX_LEN {
            return Err(MerkleError::InvalidFrontier { reason: "too long" });
        }
        let (version, rest) = bytes
            .split_first()
            .ok_or(MerkleError::InvalidFrontier { reason: "empty" })?;
        if *version != FRONTIER_VERSION {
            return Err(MerkleError::InvalidFrontier {
                reason: "unsupported version",
            });
        }
        if rest.len() < 8 {
            return Err(MerkleError::InvalidFrontier {
                reason: "truncated",
            });
        }
        let (size_bytes, hashes) = rest.split_at(8);
        let mut sb = [0u8; 8];
        sb.copy_from_slice(size_bytes);
        let size = u64::from_be_bytes(sb);
        if hashes.len() != size.count_ones() as usize * HASH_LEN {
            return Err(MerkleError::InvalidFrontier {
                reason: "length does not match size",
            });
        }
        let nodes = hashes
            .chunks_exact(HASH_LEN)
            .map(|c| {
                let mut h = [0u8; HASH_LEN];
                h.copy_from_slice(c);
                h
            })
            .collect();
        Ok(Self { size, nodes })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn known_roots() {
        // RFC 6962 test tree (transparency-dev/merkle testdata): 8 leaves.
        let data: [&[u8]; 8] = [
            b"",
            &[0x00],
            &[0x10],
            &[0x20, 0x21],
            &[0x30, 0x31],
            &[0x40, 0x41, 0x42, 0x43],
            &[0x50, 0x51, 0x52, 0x53, 0x54, 0x55, 0x56, 0x57],
            &[
                0x60, 0x61, 0x62, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68, 0x69, 0x6a, 0x6b, 0x6c, 0x6d,
                0x6e, 0x6f,
            ],
        ];
        let leaves: Vec<Hash> = data.iter().map(|d| leaf_hash(d)).collect();
        assert_eq!(
            hex::encode(root(&leaves)),
            "5dc9da79a70659a9ad559cb701ded9a2ab9d823aad2f4960cfe370eff4604328"
        );
        assert_eq!(
            hex::encode(root(&leaves[..3])),
            "aeb6bcfe274b70a14fb067a5e5578264db0fa9b51af5e0ba159158f329e06e77"
        );
        assert_eq!(
            hex::encode(empty_root()),
            "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855"
        );
    }

    #[test]
    fn huge_sizes_do_not_panic() {
        let h = [0u8; 32];
        let _ = verify_inclusion(u64::MAX - 1, u64::MAX, &h, &[h; 64], &h);
        let _ = verify_inclusion(1 << 63, u64::MAX, &h, &[h; 3], &h);
        let _ = verify_consistency(u64::MAX - 1, u64::MAX, &h, &h, &[h; 64]);
        let _ = verify_consistency(1 << 63, u64::MAX, &h, &h, &[h; 2]);
        let _ = verify_consistency(3, u64::MAX, &h, &h, &[h]);
        let mut f = Frontier::from_bytes(&{
            let mut b = vec![1u8];
            b.extend_from_slice(&u64::MAX.to_be_bytes());
            b.extend_from_slice(&[0u8; 64 * 32]);
            b
        })
        .expect("max frontier decodes");
        assert_eq!(f.push(h), Err(MerkleError::TreeFull));
    }
}
