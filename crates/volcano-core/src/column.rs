//! One column of plain data. The store dispatches on the column type once per operation, never per particle.

use glam::Vec3A;

use crate::attr::{AttrDef, AttrKind};

/// A typed column.
#[derive(Clone, Debug, PartialEq)]
pub enum Column {
    F32(Vec<f32>),
    Vec3(Vec<Vec3A>),
    U32(Vec<u32>),
    U8(Vec<u8>),
}

macro_rules! each_column {
    ($col:expr, $v:ident => $body:expr) => {
        match $col {
            Column::F32($v) => $body,
            Column::Vec3($v) => $body,
            Column::U32($v) => $body,
            Column::U8($v) => $body,
        }
    };
}

impl Column {
    /// A column of `len` default values of `def`.
    pub fn new(def: &AttrDef, len: usize) -> Self {
        let mut c = Self::empty(def.kind);
        c.extend_default(def, len);
        c
    }

    pub fn empty(kind: AttrKind) -> Self {
        match kind {
            AttrKind::F32 => Column::F32(Vec::new()),
            AttrKind::Vec3 => Column::Vec3(Vec::new()),
            AttrKind::U32 => Column::U32(Vec::new()),
            AttrKind::U8 => Column::U8(Vec::new()),
        }
    }

    pub fn kind(&self) -> AttrKind {
        match self {
            Column::F32(_) => AttrKind::F32,
            Column::Vec3(_) => AttrKind::Vec3,
            Column::U32(_) => AttrKind::U32,
            Column::U8(_) => AttrKind::U8,
        }
    }

    pub fn len(&self) -> usize {
        each_column!(self, v => v.len())
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Bytes per element in [`Column::write_le`] (vectors as three `f32`, without the SIMD padding).
    pub fn element_bytes(kind: AttrKind) -> usize {
        match kind {
            AttrKind::F32 | AttrKind::U32 => 4,
            AttrKind::Vec3 => 12,
            AttrKind::U8 => 1,
        }
    }

    /// Appends the values as little-endian bytes (for checkpoints and state hashes; bit exact).
    pub fn write_le(&self, out: &mut Vec<u8>) {
        match self {
            Column::F32(v) => put_le(v, out),
            Column::Vec3(v) => put_le(v, out),
            Column::U32(v) => put_le(v, out),
            Column::U8(v) => out.extend_from_slice(v),
        }
    }

    /// [`Column::write_le`] into `w`, a block at a time (a checkpoint streams the store's columns without a
    /// copy of them): the same bytes.
    pub fn write_le_to(&self, w: &mut impl std::io::Write) -> std::io::Result<()> {
        match self {
            Column::F32(v) => stream_le(v, w),
            Column::Vec3(v) => stream_le(v, w),
            Column::U32(v) => stream_le(v, w),
            Column::U8(v) => w.write_all(v),
        }
    }

    /// `ids` as [`Column::U32`] writes them, without making a column of them.
    pub fn write_u32s_le(ids: &[u32], out: &mut Vec<u8>) {
        put_le(ids, out)
    }

    /// `ids` as [`Column::write_le_to`] streams a [`Column::U32`], without making a column of them.
    pub fn write_u32s_le_to(ids: &[u32], w: &mut impl std::io::Write) -> std::io::Result<()> {
        stream_le(ids, w)
    }

    /// The column of `kind` written by [`Column::write_le`]; `None` when the byte count does not fit the kind.
    pub fn read_le(kind: AttrKind, bytes: &[u8]) -> Option<Column> {
        if !bytes.len().is_multiple_of(Self::element_bytes(kind)) {
            return None;
        }
        let f32s = || bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]));
        Some(match kind {
            AttrKind::F32 => Column::F32(f32s().collect()),
            AttrKind::Vec3 => {
                let v: Vec<f32> = f32s().collect();
                Column::Vec3(v.chunks_exact(3).map(|c| Vec3A::new(c[0], c[1], c[2])).collect())
            }
            AttrKind::U32 => {
                Column::U32(bytes.chunks_exact(4).map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
            }
            AttrKind::U8 => Column::U8(bytes.to_vec()),
        })
    }

    /// Appends `n` default values of `def`.
    pub fn extend_default(&mut self, def: &AttrDef, n: usize) {
        let d = def.default;
        match self {
            Column::F32(v) => v.resize(v.len() + n, d),
            Column::Vec3(v) => v.resize(v.len() + n, Vec3A::splat(d)),
            Column::U32(v) => v.resize(v.len() + n, d as u32),
            Column::U8(v) => v.resize(v.len() + n, d as u8),
        }
    }

    /// Appends all values of `other` (same kind; checked by the store).
    pub fn append(&mut self, other: &Column) {
        match (self, other) {
            (Column::F32(a), Column::F32(b)) => a.extend_from_slice(b),
            (Column::Vec3(a), Column::Vec3(b)) => a.extend_from_slice(b),
            (Column::U32(a), Column::U32(b)) => a.extend_from_slice(b),
            (Column::U8(a), Column::U8(b)) => a.extend_from_slice(b),
            (a, b) => unreachable!("column kinds differ: {:?} vs {:?}", a.kind(), b.kind()),
        }
    }

    /// Keeps the rows whose `keep` flag is set, in their order.
    pub fn retain_mask(&mut self, keep: &[bool]) {
        each_column!(self, v => {
            let mut i = 0;
            v.retain(|_| {
                let k = keep[i];
                i += 1;
                k
            })
        })
    }

    /// New row `i` takes old row `perm[i]` (`perm` is a permutation of `0..len`).
    pub fn permute(&mut self, perm: &[u32]) {
        each_column!(self, v => {
            let old = std::mem::take(v);
            *v = perm.iter().map(|&p| old[p as usize]).collect();
        })
    }

    /// Removes every row.
    pub fn clear(&mut self) {
        each_column!(self, v => v.clear())
    }

    /// Sets every value to the default of `def` (used to zero accumulated attributes at the start of a step).
    pub fn fill_default(&mut self, def: &AttrDef) {
        let n = self.len();
        self.clear();
        self.extend_default(def, n);
    }

    /// Index and value of the first non-finite entry, for the finite check. Integer columns are always finite.
    pub fn first_non_finite(&self) -> Option<(usize, String)> {
        use rayon::prelude::*;
        match self {
            Column::F32(v) => v.par_iter().position_first(|x| !x.is_finite()).map(|i| (i, format!("{}", v[i]))),
            Column::Vec3(v) => {
                v.par_iter().position_first(|x| !x.is_finite()).map(|i| (i, format!("{:?}", v[i].to_array())))
            }
            Column::U32(_) | Column::U8(_) => None,
        }
    }

    pub fn as_f32(&self) -> Option<&[f32]> {
        if let Column::F32(v) = self { Some(v) } else { None }
    }
    pub fn as_f32_mut(&mut self) -> Option<&mut [f32]> {
        if let Column::F32(v) = self { Some(v) } else { None }
    }
    pub fn as_vec3(&self) -> Option<&[Vec3A]> {
        if let Column::Vec3(v) = self { Some(v) } else { None }
    }
    pub fn as_vec3_mut(&mut self) -> Option<&mut [Vec3A]> {
        if let Column::Vec3(v) = self { Some(v) } else { None }
    }
    pub fn as_u32(&self) -> Option<&[u32]> {
        if let Column::U32(v) = self { Some(v) } else { None }
    }
    pub fn as_u32_mut(&mut self) -> Option<&mut [u32]> {
        if let Column::U32(v) = self { Some(v) } else { None }
    }
    pub fn as_u8(&self) -> Option<&[u8]> {
        if let Column::U8(v) = self { Some(v) } else { None }
    }
    pub fn as_u8_mut(&mut self) -> Option<&mut [u8]> {
        if let Column::U8(v) = self { Some(v) } else { None }
    }
}

/// A value's little-endian bytes in [`Column::write_le`] (vectors as three `f32`, without the SIMD padding).
trait LeBytes {
    const BYTES: usize;
    fn put(&self, out: &mut Vec<u8>);
}

impl LeBytes for f32 {
    const BYTES: usize = 4;
    fn put(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
}

impl LeBytes for u32 {
    const BYTES: usize = 4;
    fn put(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
}

impl LeBytes for Vec3A {
    const BYTES: usize = 12;
    fn put(&self, out: &mut Vec<u8>) {
        self.to_array().iter().for_each(|x| x.put(out));
    }
}

fn put_le<T: LeBytes>(v: &[T], out: &mut Vec<u8>) {
    out.reserve(v.len() * T::BYTES);
    v.iter().for_each(|x| x.put(out));
}

/// [`put_le`] into `w` through a buffer of 16k values.
fn stream_le<T: LeBytes>(v: &[T], w: &mut impl std::io::Write) -> std::io::Result<()> {
    let mut buf = Vec::with_capacity((1 << 14) * T::BYTES);
    for c in v.chunks(1 << 14) {
        buf.clear();
        put_le(c, &mut buf);
        w.write_all(&buf)?;
    }
    Ok(())
}
