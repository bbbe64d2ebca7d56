//! What the fuzz targets share: starting from a valid file and editing it, so that the fuzzer
//! reaches the checks behind the magic, the version and the counts.

/// The input's first byte picks the mode: even, the rest of the input is the file itself; odd,
/// the file is `base` edited by the rest. Returns the file and the first byte.
pub fn file_from(data: &[u8], base: &[u8]) -> (Vec<u8>, u8) {
    let Some((&mode, rest)) = data.split_first() else {
        return (Vec::new(), 0);
    };
    if mode % 2 == 0 {
        return (rest.to_vec(), mode);
    }
    (edit(base, rest), mode)
}

/// `edits[0]` cuts the file (0 keeps it whole, k keeps k/256 of it); then 9-byte edits: a kind,
/// a little-endian u32 offset (modulo the length), a u32 value written there as one byte, a
/// little-endian u32, a big-endian u32 or a big-endian u16 (the fields of our model files and
/// of MP4 boxes).
pub fn edit(base: &[u8], edits: &[u8]) -> Vec<u8> {
    let mut b = base.to_vec();
    let Some((&cut, rest)) = edits.split_first() else {
        return b;
    };
    overwrite(&mut b, rest, 0..base.len());
    if cut != 0 {
        b.truncate(b.len() * cut as usize / 256);
    }
    b
}

/// `base` with the 9-byte edits of [`edit`] (no cut) landing only inside `within`: damage to
/// the samples of a video whose container stays valid.
pub fn edit_within(base: &[u8], edits: &[u8], within: std::ops::Range<usize>) -> Vec<u8> {
    let mut b = base.to_vec();
    overwrite(&mut b, edits, within);
    b
}

/// Applies 9-byte edits at offsets taken modulo `within`'s length from its start.
fn overwrite(b: &mut [u8], edits: &[u8], within: std::ops::Range<usize>) {
    if within.is_empty() {
        return;
    }
    for e in edits.chunks_exact(9) {
        let at =
            within.start + u32::from_le_bytes([e[1], e[2], e[3], e[4]]) as usize % within.len();
        let v = u32::from_le_bytes([e[5], e[6], e[7], e[8]]);
        let bytes: Vec<u8> = match e[0] % 4 {
            0 => vec![v as u8],
            1 => v.to_le_bytes().to_vec(),
            2 => v.to_be_bytes().to_vec(),
            _ => (v as u16).to_be_bytes().to_vec(),
        };
        let n = bytes.len().min(within.end - at);
        b[at..at + n].copy_from_slice(&bytes[..n]);
    }
}
