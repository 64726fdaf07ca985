//! A bounds-checked little-endian cursor over a byte slice, shared by the binary parsers
//! (COLMAP `.bin`, PLY bodies).
//!
//! Invariants: every read checks the remaining length first and fails with a
//! [`SceneError::Malformed`] naming the file, the byte offset and the field being read; no read
//! ever panics. [`ByteReader::count`] refuses element counts that could not fit in the bytes that
//! remain, so callers may allocate `Vec::with_capacity(count)` from its result without risk.

use super::types::SceneError;

/// A cursor over `data`, reporting errors against `file`.
pub(crate) struct ByteReader<'a> {
    data: &'a [u8],
    pos: usize,
    file: &'a str,
}

impl<'a> ByteReader<'a> {
    pub(crate) fn new(data: &'a [u8], file: &'a str) -> Self {
        ByteReader { data, pos: 0, file }
    }

    /// The current byte offset from the start of the data.
    pub(crate) fn pos(&self) -> usize {
        self.pos
    }

    pub(crate) fn remaining(&self) -> usize {
        self.data.len() - self.pos
    }

    /// An error at the current offset.
    pub(crate) fn error(&self, what: &str, message: impl Into<String>) -> SceneError {
        self.error_at(self.pos, what, message)
    }

    pub(crate) fn error_at(
        &self,
        offset: usize,
        what: &str,
        message: impl Into<String>,
    ) -> SceneError {
        SceneError::malformed(self.file, format!("byte {offset} ({what})"), message)
    }

    /// Take `n` bytes, or fail naming `what` when fewer remain.
    pub(crate) fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], SceneError> {
        if self.remaining() < n {
            return Err(self.error(
                what,
                format!("truncated: need {n} bytes, only {} left", self.remaining()),
            ));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn array<const N: usize>(&mut self, what: &str) -> Result<[u8; N], SceneError> {
        let s = self.take(N, what)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }

    pub(crate) fn u8(&mut self, what: &str) -> Result<u8, SceneError> {
        Ok(self.array::<1>(what)?[0])
    }
    pub(crate) fn i32(&mut self, what: &str) -> Result<i32, SceneError> {
        Ok(i32::from_le_bytes(self.array(what)?))
    }
    pub(crate) fn u32(&mut self, what: &str) -> Result<u32, SceneError> {
        Ok(u32::from_le_bytes(self.array(what)?))
    }
    pub(crate) fn u64(&mut self, what: &str) -> Result<u64, SceneError> {
        Ok(u64::from_le_bytes(self.array(what)?))
    }
    pub(crate) fn f64(&mut self, what: &str) -> Result<f64, SceneError> {
        Ok(f64::from_le_bytes(self.array(what)?))
    }

    /// A finite f64.
    pub(crate) fn finite_f64(&mut self, what: &str) -> Result<f64, SceneError> {
        let at = self.pos;
        let v = self.f64(what)?;
        if !v.is_finite() {
            return Err(self.error_at(at, what, format!("value {v} is not finite")));
        }
        Ok(v)
    }

    /// A NUL-terminated UTF-8 string of at most `max_len` bytes.
    pub(crate) fn cstr(&mut self, what: &str, max_len: usize) -> Result<&'a str, SceneError> {
        let start = self.pos;
        let rest = &self.data[start..];
        let window = &rest[..rest.len().min(max_len + 1)];
        let Some(end) = window.iter().position(|&b| b == 0) else {
            return Err(if rest.len() <= max_len {
                self.error(
                    what,
                    "truncated: string is not NUL-terminated before the end of the file",
                )
            } else {
                self.error(what, format!("string longer than {max_len} bytes"))
            });
        };
        let s = std::str::from_utf8(&rest[..end])
            .map_err(|e| self.error(what, format!("string is not valid UTF-8: {e}")))?;
        self.pos = start + end + 1;
        Ok(s)
    }

    /// Read a u64 element count and check that `count * min_elem_size` bytes can still follow,
    /// so an absurd count fails here instead of driving a huge allocation.
    pub(crate) fn count(&mut self, what: &str, min_elem_size: usize) -> Result<usize, SceneError> {
        let at = self.pos;
        let n = self.u64(what)?;
        self.check_count(at, n, what, min_elem_size)
    }

    /// Check a count read elsewhere against the remaining bytes (see [`Self::count`]).
    pub(crate) fn check_count(
        &self,
        at: usize,
        n: u64,
        what: &str,
        min_elem_size: usize,
    ) -> Result<usize, SceneError> {
        let need = (n as u128) * (min_elem_size as u128);
        if need > self.remaining() as u128 {
            return Err(self.error_at(
                at,
                what,
                format!(
                    "count {n} needs at least {need} more bytes but only {} remain (truncated file or corrupt count)",
                    self.remaining()
                ),
            ));
        }
        Ok(n as usize)
    }

    /// Fail when bytes remain after the last record (a count smaller than the content).
    pub(crate) fn expect_end(&self, what: &str) -> Result<(), SceneError> {
        if self.remaining() != 0 {
            return Err(self.error(
                what,
                format!(
                    "{} unexpected trailing bytes after the last record (count too small?)",
                    self.remaining()
                ),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn take_past_end_names_offset_and_field() {
        let data = [1u8, 2, 3];
        let mut r = ByteReader::new(&data, "f.bin");
        assert_eq!(r.u8("a").unwrap(), 1);
        let e = r.u32("field_b").unwrap_err().to_string();
        assert!(
            e.contains("f.bin") && e.contains("byte 1") && e.contains("field_b"),
            "{e}"
        );
    }

    #[test]
    fn count_refuses_counts_larger_than_remaining_bytes() {
        let mut data = u64::MAX.to_le_bytes().to_vec();
        data.extend_from_slice(&[0u8; 16]);
        let mut r = ByteReader::new(&data, "f.bin");
        let e = r.count("num_things", 8).unwrap_err().to_string();
        assert!(e.contains("num_things") && e.contains("count"), "{e}");
        let mut data = 2u64.to_le_bytes().to_vec();
        data.extend_from_slice(&[0u8; 16]);
        let mut r = ByteReader::new(&data, "f.bin");
        assert_eq!(r.count("num_things", 8).unwrap(), 2);
    }

    #[test]
    fn cstr_requires_terminator_and_utf8() {
        let mut r = ByteReader::new(b"abc\0def", "f");
        assert_eq!(r.cstr("name", 100).unwrap(), "abc");
        assert!(r.cstr("name", 100).unwrap_err().to_string().contains("NUL"));
        let mut r = ByteReader::new(b"\xff\xfe\0", "f");
        assert!(
            r.cstr("name", 100)
                .unwrap_err()
                .to_string()
                .contains("UTF-8")
        );
        let mut r = ByteReader::new(b"abcdef\0", "f");
        assert!(
            r.cstr("name", 3)
                .unwrap_err()
                .to_string()
                .contains("longer")
        );
    }

    #[test]
    fn finite_f64_refuses_nan() {
        let data = f64::NAN.to_le_bytes();
        let mut r = ByteReader::new(&data, "f");
        assert!(
            r.finite_f64("qw")
                .unwrap_err()
                .to_string()
                .contains("not finite")
        );
    }
}
