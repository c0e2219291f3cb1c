//! NumPy `.npy` files of float32 matrices (descriptors) and the id lists that go with them.
//!
//! Only what aegis needs: little-endian float32 (`'<f4'`), C order, two dimensions, format
//! versions 1.0 to 3.0 on reading and 1.0 on writing. Writes are atomic (temporary file in the
//! same folder, then rename), so a killed run never leaves half a file under the final name.

pub use crate::data::atomic::{commit_all, stage, write_atomic, Staged};
use crate::{Error, Result};
use std::path::Path;

const MAGIC: &[u8] = b"\x93NUMPY";

/// Writes `data` (`rows * cols` values, row-major) as a `[rows, cols]` float32 `.npy` file.
pub fn write_npy_f32(path: &Path, rows: usize, cols: usize, data: &[f32]) -> Result<()> {
    stage_npy_f32(path, rows, cols, data)?.commit()
}

/// [`write_npy_f32`] up to the rename: the file is written in full beside `path` and put in
/// place by [`Staged::commit`].
pub fn stage_npy_f32(path: &Path, rows: usize, cols: usize, data: &[f32]) -> Result<Staged> {
    if rows * cols != data.len() {
        return Err(Error::Invalid(format!(
            "write_npy_f32 {}: shape [{rows}, {cols}] needs {} values, got {}",
            path.display(),
            rows * cols,
            data.len()
        )));
    }
    let mut header =
        format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({rows}, {cols}), }}");
    // Magic (6) + version (2) + length (2) + header + '\n' must be a multiple of 64.
    let unpadded = MAGIC.len() + 4 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    let mut bytes = Vec::with_capacity(10 + header.len() + data.len() * 4);
    bytes.extend_from_slice(MAGIC);
    bytes.extend_from_slice(&[1, 0]);
    bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    for v in data {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    stage(path, &bytes)
}

/// Reads a 2-D float32 `.npy` file: `([rows, cols], values in row-major order)`.
pub fn read_npy_f32(path: &Path) -> Result<([usize; 2], Vec<f32>)> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let bad = |msg: String| Error::dataset(path, msg);
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        return Err(bad("not a .npy file (no \\x93NUMPY magic)".into()));
    }
    let (hlen, hstart) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
        v => return Err(bad(format!("unsupported .npy format version {v}"))),
    };
    let header = bytes
        .get(hstart..hstart + hlen)
        .ok_or_else(|| bad("truncated .npy header".into()))?;
    let header = String::from_utf8_lossy(header);
    let descr = dict_value(&header, "descr").ok_or_else(|| bad("header has no 'descr'".into()))?;
    if !matches!(
        descr.trim_matches(|c| c == '\'' || c == '"'),
        "<f4" | "=f4" | "f4"
    ) {
        return Err(bad(format!(
            "dtype {descr} is not little-endian float32 ('<f4'); save with arr.astype('<f4')"
        )));
    }
    let fortran = dict_value(&header, "fortran_order").unwrap_or("False");
    if fortran.starts_with("True") {
        return Err(bad(
            "Fortran-order array; save a C-order one (np.ascontiguousarray)".into(),
        ));
    }
    let shape = parse_shape(&header).ok_or_else(|| bad("cannot parse 'shape'".into()))?;
    if shape.len() != 2 {
        return Err(bad(format!(
            "shape {shape:?} is not 2-D; descriptors are [clouds, dim]"
        )));
    }
    let body = &bytes[hstart + hlen..];
    let Some(need) = shape[0]
        .checked_mul(shape[1])
        .and_then(|n| n.checked_mul(4))
    else {
        return Err(bad(format!(
            "shape [{}, {}] is impossibly large (its byte count overflows); the file has {} \
             data bytes",
            shape[0],
            shape[1],
            body.len()
        )));
    };
    if body.len() != need {
        return Err(bad(format!(
            "shape [{}, {}] needs {need} data bytes, file has {}",
            shape[0],
            shape[1],
            body.len()
        )));
    }
    let data = body
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    Ok(([shape[0], shape[1]], data))
}

/// The raw text after `'key':` in a .npy header dict, up to the next comma or `}` outside
/// quotes and brackets (a structured dtype such as `[('a', '<f4'), ('b', '<f4')]` is one value).
fn dict_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let at = header
        .find(&format!("'{key}'"))
        .or_else(|| header.find(&format!("\"{key}\"")))?;
    let rest = &header[at + key.len() + 2..];
    let rest = rest.trim_start().strip_prefix(':')?.trim_start();
    let (mut depth, mut quote) = (0usize, None);
    let mut end = rest.len();
    for (i, c) in rest.char_indices() {
        match (quote, c) {
            (Some(q), _) if c == q => quote = None,
            (Some(_), _) => {}
            (None, '\'' | '"') => quote = Some(c),
            (None, '[' | '(' | '{') => depth += 1,
            (None, ']' | ')') if depth > 0 => depth -= 1,
            (None, '}') if depth > 0 => depth -= 1,
            (None, ',' | '}') if depth == 0 => {
                end = i;
                break;
            }
            _ => {}
        }
    }
    Some(rest[..end].trim())
}

/// The tuple after `'shape':`.
fn parse_shape(header: &str) -> Option<Vec<usize>> {
    let at = header
        .find("'shape'")
        .or_else(|| header.find("\"shape\""))?;
    let rest = &header[at..];
    let open = rest.find('(')?;
    let close = rest.find(')')?;
    rest[open + 1..close]
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().ok())
        .collect()
}

/// Writes one id per line (for example `scene0707_00/15`), atomically.
pub fn write_ids(path: &Path, ids: &[String]) -> Result<()> {
    stage_ids(path, ids)?.commit()
}

/// [`write_ids`] up to the rename: the file is written in full beside `path` and put in place
/// by [`Staged::commit`].
pub fn stage_ids(path: &Path, ids: &[String]) -> Result<Staged> {
    let mut text = String::with_capacity(ids.len() * 16);
    for id in ids {
        check_id(id)?;
        text.push_str(id);
        text.push('\n');
    }
    stage(path, text.as_bytes())
}

/// Whether `id` can be one line of an ids file: not empty and without a newline.
pub fn check_id(id: &str) -> Result<()> {
    if id.contains('\n') || id.is_empty() {
        return Err(Error::Invalid(format!(
            "id {id:?} is empty or has a newline"
        )));
    }
    Ok(())
}

/// Reads one id per line; surrounding whitespace is trimmed and blank lines are skipped.
pub fn read_ids(path: &Path) -> Result<Vec<String>> {
    let text = crate::data::read_text(path)?;
    Ok(text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .map(String::from)
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    fn tmp(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("aegis-npy-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir.join(name)
    }

    #[test]
    fn header_is_byte_identical_to_numpy() {
        // What numpy 2.4 writes for np.arange(6, dtype='<f4').reshape(2, 3).
        let p = tmp("a.npy");
        let data: Vec<f32> = (0..6).map(|i| i as f32).collect();
        write_npy_f32(&p, 2, 3, &data).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        let mut want =
            b"\x93NUMPY\x01\x00v\x00{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }"
                .to_vec();
        want.resize(127, b' ');
        want.push(b'\n');
        assert_eq!(&bytes[..128], &want[..]);
        assert_eq!(bytes.len(), 128 + 24);
        assert_eq!(read_npy_f32(&p).unwrap(), ([2, 3], data));
    }

    #[test]
    fn round_trip_sizes_and_empty() {
        for &(r, c) in &[(0usize, 256usize), (1, 1), (7, 33), (1000, 3)] {
            let p = tmp(&format!("r{r}x{c}.npy"));
            let data: Vec<f32> = (0..r * c).map(|i| (i as f32).sin()).collect();
            write_npy_f32(&p, r, c, &data).unwrap();
            let (shape, back) = read_npy_f32(&p).unwrap();
            assert_eq!(shape, [r, c]);
            assert_eq!(back, data);
            let len = std::fs::read(&p).unwrap().len();
            assert_eq!((len - r * c * 4) % 64, 0, "header not 64-aligned");
        }
        assert!(write_npy_f32(&tmp("bad.npy"), 2, 2, &[1.0]).is_err());
    }

    fn with_header(header: &str, body: usize) -> Vec<u8> {
        let mut b = MAGIC.to_vec();
        b.extend_from_slice(&[1, 0]);
        b.extend_from_slice(&(header.len() as u16).to_le_bytes());
        b.extend_from_slice(header.as_bytes());
        b.resize(b.len() + body, 0);
        b
    }

    #[test]
    fn clear_errors_for_what_it_cannot_read() {
        let cases = [
            (
                "{'descr': '<f8', 'fortran_order': False, 'shape': (2, 2), }\n",
                32,
                "float32",
            ),
            (
                "{'descr': '<f4', 'fortran_order': True, 'shape': (2, 2), }\n",
                16,
                "Fortran",
            ),
            (
                "{'descr': '<f4', 'fortran_order': False, 'shape': (3,), }\n",
                12,
                "2-D",
            ),
            (
                "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 2), }\n",
                12,
                "needs 16",
            ),
            // Shapes whose byte count overflows: a panic (rows * dim wrapped) and a false
            // count before.
            (
                "{'descr': '<f4', 'fortran_order': False, 'shape': (12, 4611686018427387907), }\n",
                144,
                "impossibly large",
            ),
            (
                "{'descr': '<f4', 'fortran_order': False, 'shape': (4294967296, 4294967296), }\n",
                0,
                "impossibly large",
            ),
        ];
        for (i, (h, body, want)) in cases.iter().enumerate() {
            let p = tmp(&format!("e{i}.npy"));
            std::fs::write(&p, with_header(h, *body)).unwrap();
            let e = read_npy_f32(&p).unwrap_err().to_string();
            assert!(e.contains(want) && e.contains(&format!("e{i}.npy")), "{e}");
        }
        let p = tmp("text.npy");
        std::fs::write(&p, "hello").unwrap();
        assert!(read_npy_f32(&p).unwrap_err().to_string().contains("magic"));
        assert!(read_npy_f32(&tmp("missing.npy")).is_err());
    }

    #[test]
    fn ids_round_trip() {
        let p = tmp("ids.txt");
        let ids: Vec<String> = vec!["scene0707_00/0".into(), "scene0707_00/15".into()];
        write_ids(&p, &ids).unwrap();
        assert_eq!(
            std::fs::read_to_string(&p).unwrap(),
            "scene0707_00/0\nscene0707_00/15\n"
        );
        std::fs::write(&p, "a/1\r\n\n  b/2 \n").unwrap();
        assert_eq!(read_ids(&p).unwrap(), vec!["a/1", "b/2"]);
        assert!(write_ids(&p, &["x\ny".into()]).is_err());
    }

    /// A byte-order mark (Notepad) is not part of the first id; UTF-16 is named.
    #[test]
    fn ids_with_a_byte_order_mark_or_in_utf16() {
        let p = tmp("bom.ids.txt");
        std::fs::write(&p, b"\xEF\xBB\xBFscene0002_00/0\r\nscene0002_00/15\r\n").unwrap();
        assert_eq!(read_ids(&p).unwrap(), ["scene0002_00/0", "scene0002_00/15"]);
        std::fs::write(&p, b"\xFF\xFEs\x00c\x00").unwrap();
        let e = read_ids(&p).unwrap_err().to_string();
        assert!(e.contains("bom.ids.txt") && e.contains("UTF-16"), "{e}");
    }
}
