//! Little-endian binary writing and bounds-checked reading for the versioned model files.
//! A reader never panics: running off the end or meeting a non-finite number is an error
//! message the loader wraps with the file's name.

pub struct Writer {
    pub bytes: Vec<u8>,
}

impl Writer {
    /// Starts a file with its 8-byte magic and a format version.
    pub fn new(magic: &[u8; 8], version: u32) -> Writer {
        let mut w = Writer {
            bytes: magic.to_vec(),
        };
        w.u32(version);
        w
    }

    pub fn u32(&mut self, v: u32) {
        self.bytes.extend_from_slice(&v.to_le_bytes());
    }

    pub fn f32(&mut self, v: f32) {
        self.bytes.extend_from_slice(&v.to_le_bytes());
    }

    pub fn f32s(&mut self, vs: &[f32]) {
        for &v in vs {
            self.f32(v);
        }
    }

    pub fn i8s(&mut self, vs: &[i8]) {
        self.bytes.extend(vs.iter().map(|&v| v as u8));
    }

    pub fn str(&mut self, s: &str) {
        self.u32(s.len() as u32);
        self.bytes.extend_from_slice(s.as_bytes());
    }
}

pub struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    /// Checks the magic and the version; returns the reader positioned after them.
    pub fn open(bytes: &'a [u8], magic: &[u8; 8], version: u32) -> Result<Reader<'a>, String> {
        Self::open_versions(bytes, magic, version..=version).map(|(r, _)| r)
    }

    /// [`Reader::open`] for a format whose versions in `versions` are all read; also returns
    /// the file's.
    pub fn open_versions(
        bytes: &'a [u8],
        magic: &[u8; 8],
        versions: std::ops::RangeInclusive<u32>,
    ) -> Result<(Reader<'a>, u32), String> {
        if bytes.is_empty() {
            return Err("empty file (0 bytes)".into());
        }
        let m = bytes.len().min(magic.len());
        if bytes[..m] != magic[..m] {
            return Err(format!(
                "wrong magic (expected {:?}); is this the right kind of file?",
                String::from_utf8_lossy(magic).trim_end_matches('\0')
            ));
        }
        if bytes.len() < 12 {
            return Err(format!(
                "truncated: {} bytes, shorter than the 12-byte header",
                bytes.len()
            ));
        }
        let mut r = Reader { bytes, pos: 8 };
        let v = r.u32()?;
        if !versions.contains(&v) {
            let reads = if versions.start() == versions.end() {
                format!("version {}", versions.start())
            } else {
                format!("versions {} to {}", versions.start(), versions.end())
            };
            return Err(format!("format version {v}, this build reads {reads}"));
        }
        Ok((r, v))
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        if self.bytes.len() - self.pos < n {
            return Err(format!(
                "truncated: needed {n} more bytes at offset {}, file has {}",
                self.pos,
                self.bytes.len()
            ));
        }
        let s = &self.bytes[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    pub fn u32(&mut self) -> Result<u32, String> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    /// A count that must lie in `1..=max` (or `0..=max` when `allow_zero`), checked before any
    /// allocation sized by it.
    pub fn count(&mut self, what: &str, max: u32, allow_zero: bool) -> Result<usize, String> {
        let n = self.u32()?;
        if n > max || (n == 0 && !allow_zero) {
            return Err(format!("{what} = {n} is out of range (1..={max})"));
        }
        Ok(n as usize)
    }

    pub fn f32(&mut self) -> Result<f32, String> {
        let b = self.take(4)?;
        let v = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
        if !v.is_finite() {
            return Err(format!("non-finite number at offset {}", self.pos - 4));
        }
        Ok(v)
    }

    pub fn f32s(&mut self, n: usize) -> Result<Vec<f32>, String> {
        if (self.bytes.len() - self.pos) / 4 < n {
            return Err(format!(
                "truncated: needed {n} numbers at offset {}, file has {} bytes",
                self.pos,
                self.bytes.len()
            ));
        }
        (0..n).map(|_| self.f32()).collect()
    }

    pub fn i8s(&mut self, n: usize) -> Result<Vec<i8>, String> {
        Ok(self.take(n)?.iter().map(|&b| b as i8).collect())
    }

    pub fn str(&mut self) -> Result<String, String> {
        let n = self.count("string length", 1 << 20, true)?;
        let b = self.take(n)?;
        String::from_utf8(b.to_vec()).map_err(|_| "a text field is not UTF-8".to_string())
    }

    /// Fails unless every byte has been read.
    pub fn finish(&self) -> Result<(), String> {
        if self.pos != self.bytes.len() {
            return Err(format!(
                "{} unexpected bytes after the end of the data",
                self.bytes.len() - self.pos
            ));
        }
        Ok(())
    }
}
