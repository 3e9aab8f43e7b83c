//! Saving and loading a network (structure plus weights) as a checked binary file.
//!
//! Layout, little-endian: the magic `TOPOSPN\0`, a format version (`u32`),
//! the payload length (`u64`), the payload, and its FNV-1a 64-bit checksum.
//! The payload lists variables, blocks, outputs, labels and parameters.
//! Reading is strict: a wrong magic, version, length or checksum, trailing
//! bytes, or a structure that fails validation are errors, never panics.

use std::path::Path;

use crate::Error;
use crate::network::{Block, BlockId, BlockKind, Network, Output, VarId, Variable};

const MAGIC: &[u8; 8] = b"TOPOSPN\0";
/// Version of the file format written by [`to_bytes`].
pub const FORMAT_VERSION: u32 = 1;

/// FNV-1a, 64 bit: cheap and enough to catch corruption (not tampering).
pub fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// Serialises a network.
pub fn to_bytes(net: &Network) -> Vec<u8> {
    let mut p = Vec::with_capacity(64 + net.params.len() * 8 + net.blocks.len() * 24);
    let u32le = |p: &mut Vec<u8>, x: u32| p.extend_from_slice(&x.to_le_bytes());
    u32le(&mut p, net.vars.len() as u32);
    for v in &net.vars {
        u32le(&mut p, v.arity);
        p.push(v.soft as u8);
    }
    u32le(&mut p, net.blocks.len() as u32);
    for b in &net.blocks {
        let (tag, var) = match b.kind {
            BlockKind::Indicator(v) => (0u8, v.0),
            BlockKind::SoftEvidence(v) => (1, v.0),
            BlockKind::Categorical(v) => (2, v.0),
            BlockKind::Product => (3, 0),
            BlockKind::ElementwiseProduct => (4, 0),
            BlockKind::Sum => (5, 0),
        };
        p.push(tag);
        u32le(&mut p, var);
        u32le(&mut p, b.channels);
        u32le(&mut p, b.children.len() as u32);
        for c in &b.children {
            u32le(&mut p, c.0);
        }
    }
    u32le(&mut p, net.outputs.len() as u32);
    for o in &net.outputs {
        u32le(&mut p, o.block.0);
        u32le(&mut p, o.channel);
    }
    u32le(&mut p, net.names.len() as u32);
    for n in &net.names {
        u32le(&mut p, n.len() as u32);
        p.extend_from_slice(n.as_bytes());
    }
    p.extend_from_slice(&(net.params.len() as u64).to_le_bytes());
    for w in &net.params {
        p.extend_from_slice(&w.to_le_bytes());
    }
    frame(MAGIC, FORMAT_VERSION, &p)
}

/// A checked file of `payload`: `magic`, `version` (`u32`), the payload's
/// length (`u64`), the payload, and its FNV-1a checksum, little-endian.
/// [`unframe`] reads it back.
pub fn frame(magic: &[u8; 8], version: u32, payload: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(payload.len() + 28);
    out.extend_from_slice(magic);
    out.extend_from_slice(&version.to_le_bytes());
    out.extend_from_slice(&(payload.len() as u64).to_le_bytes());
    out.extend_from_slice(payload);
    out.extend_from_slice(&fnv1a(payload).to_le_bytes());
    out
}

/// The payload of a file [`frame`] wrote with `magic` and `version`;
/// another magic or version, a wrong length, trailing bytes or a checksum
/// mismatch is [`Error::Corrupt`] (`what` names the kind of file).
pub fn unframe<'a>(
    magic: &[u8; 8],
    version: u32,
    bytes: &'a [u8],
    what: &str,
) -> Result<&'a [u8], Error> {
    let mut r = Reader::new(bytes);
    if r.take(8)? != magic {
        return Err(Error::Corrupt(format!("not {what} (bad magic)")));
    }
    let v = r.u32()?;
    if v != version {
        return Err(Error::Corrupt(format!(
            "format version {v}, this build reads {version}"
        )));
    }
    let len = r.u64()? as usize;
    let payload = r.take(len)?;
    let sum = r.u64()?;
    if r.remaining() != 0 {
        return Err(Error::Corrupt(format!("{} trailing bytes", r.remaining())));
    }
    if fnv1a(payload) != sum {
        return Err(Error::Corrupt("checksum mismatch".into()));
    }
    Ok(payload)
}

/// Strict little-endian reading of a byte slice: every read past the end,
/// and every count the rest cannot hold, is [`Error::Corrupt`].
pub struct Reader<'a> {
    b: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    /// Reads `b` from its start.
    pub fn new(b: &'a [u8]) -> Self {
        Reader { b, pos: 0 }
    }

    /// Bytes not read yet.
    pub fn remaining(&self) -> usize {
        self.b.len() - self.pos
    }

    /// The next `n` bytes.
    pub fn take(&mut self, n: usize) -> Result<&'a [u8], Error> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.b.len())
            .ok_or_else(|| {
                Error::Corrupt(format!(
                    "truncated: wanted {n} bytes at offset {}",
                    self.pos
                ))
            })?;
        let s = &self.b[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    /// One byte.
    pub fn u8(&mut self) -> Result<u8, Error> {
        Ok(self.take(1)?[0])
    }
    /// A `u32`.
    pub fn u32(&mut self) -> Result<u32, Error> {
        Ok(u32::from_le_bytes(
            self.take(4)?.try_into().expect("4 bytes"),
        ))
    }
    /// A `u64`.
    pub fn u64(&mut self) -> Result<u64, Error> {
        Ok(u64::from_le_bytes(
            self.take(8)?.try_into().expect("8 bytes"),
        ))
    }
    /// A `u32` count that must fit in what is left, `min_size` bytes per item.
    pub fn count(&mut self, min_size: usize) -> Result<usize, Error> {
        let n = self.u32()? as usize;
        if n.saturating_mul(min_size) > self.b.len() - self.pos {
            return Err(Error::Corrupt(format!("count {n} exceeds the data left")));
        }
        Ok(n)
    }
}

/// Reads a network written by [`to_bytes`], strictly.
pub fn from_bytes(bytes: &[u8]) -> Result<Network, Error> {
    let payload = unframe(MAGIC, FORMAT_VERSION, bytes, "a TopoNet SPN file")?;
    let mut r = Reader::new(payload);
    let nv = r.count(5)?;
    let mut vars = Vec::with_capacity(nv);
    for _ in 0..nv {
        let arity = r.u32()?;
        let soft = match r.u8()? {
            0 => false,
            1 => true,
            x => return Err(Error::Corrupt(format!("bad soft flag {x}"))),
        };
        if arity == 0 {
            return Err(Error::Corrupt("variable of arity 0".into()));
        }
        vars.push(Variable { arity, soft });
    }
    let nb = r.count(13)?;
    let mut blocks = Vec::with_capacity(nb);
    let mut offset = 0usize;
    for i in 0..nb {
        let tag = r.u8()?;
        let var = VarId(r.u32()?);
        let channels = r.u32()?;
        let nc = r.count(4)?;
        let mut children = Vec::with_capacity(nc);
        for _ in 0..nc {
            children.push(BlockId(r.u32()?));
        }
        let kind = match tag {
            0 => BlockKind::Indicator(var),
            1 => BlockKind::SoftEvidence(var),
            2 => BlockKind::Categorical(var),
            3 => BlockKind::Product,
            4 => BlockKind::ElementwiseProduct,
            5 => BlockKind::Sum,
            x => return Err(Error::Corrupt(format!("block {i}: unknown kind {x}"))),
        };
        // inputs and param offsets are recomputed and cross-checked by from_parts.
        let inputs = match kind {
            BlockKind::Sum => children
                .iter()
                .map(|c: &BlockId| {
                    blocks
                        .get(c.index())
                        .map(|b: &Block| b.channels)
                        .unwrap_or(0)
                })
                .fold(0u32, |a, b| a.saturating_add(b)),
            BlockKind::Categorical(v) => vars.get(v.0 as usize).map(|x| x.arity).unwrap_or(0),
            _ => 0,
        };
        let block = Block {
            kind,
            children,
            channels,
            param_offset: offset,
            inputs,
        };
        offset = offset.saturating_add(block.num_params());
        blocks.push(block);
    }
    let no = r.count(8)?;
    let mut outputs = Vec::with_capacity(no);
    for _ in 0..no {
        outputs.push(Output {
            block: BlockId(r.u32()?),
            channel: r.u32()?,
        });
    }
    let nn = r.count(4)?;
    let mut names = Vec::with_capacity(nn);
    for _ in 0..nn {
        let l = r.count(1)?;
        let s = std::str::from_utf8(r.take(l)?)
            .map_err(|_| Error::Corrupt("label is not UTF-8".into()))?;
        names.push(s.to_string());
    }
    let np = r.u64()? as usize;
    if np.saturating_mul(8) != payload.len() - r.pos {
        return Err(Error::Corrupt(format!(
            "{np} parameters do not fill the rest of the payload"
        )));
    }
    let params: Vec<f64> = (0..np)
        .map(|_| r.u64().map(f64::from_bits))
        .collect::<Result<_, _>>()?;
    if np != offset {
        return Err(Error::Corrupt(format!(
            "{np} parameters for a structure that has {offset}"
        )));
    }
    let net = Network::from_parts(vars, blocks, outputs, params, names)?;
    // Strict: a field the structure ignores (the variable of a product, the
    // declared channels of a sum the builder clamps) must hold exactly what
    // `to_bytes` writes, so every file has one meaning and one encoding.
    if to_bytes(&net) != bytes {
        return Err(Error::Corrupt("non-canonical encoding".into()));
    }
    Ok(net)
}

/// Writes a network to `path` (via a temporary file and a rename).
pub fn save(net: &Network, path: &Path) -> Result<(), Error> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, to_bytes(net))?;
    std::fs::rename(&tmp, path)?;
    Ok(())
}

/// Reads a network from `path`.
pub fn load(path: &Path) -> Result<Network, Error> {
    from_bytes(&std::fs::read(path)?)
}
