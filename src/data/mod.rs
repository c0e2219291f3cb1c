//! Data in and out: point clouds, PLY files, the ScanNetPR layout and synthetic indoor scenes.

pub mod atomic;
pub mod augment;
pub mod cloud;
pub mod inputs;
pub mod npy;
pub mod ply;
pub mod scannetpr;
pub mod synth;

pub use cloud::Cloud;
pub use ply::{
    parse_ply, read_ply, read_ply_full, write_ply, PlyCloud, PlyField, PlyFormat, ReadOptions,
};
pub use scannetpr::{Frame, ScanNetPR, SceneSet, Split};

/// A text file as a string, without the byte-order mark some editors (Windows Notepad) put
/// first; a UTF-16 file (PowerShell's default) is named as such instead of "not UTF-8".
pub fn read_text(path: &std::path::Path) -> crate::Result<String> {
    let bytes = std::fs::read(path).map_err(|e| crate::Error::io(path, e))?;
    if bytes.starts_with(&[0xFF, 0xFE]) || bytes.starts_with(&[0xFE, 0xFF]) {
        return Err(crate::Error::dataset(
            path,
            "the file is UTF-16 text; save it as UTF-8 (PowerShell: Out-File -Encoding utf8)",
        ));
    }
    let bytes = bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(&bytes);
    String::from_utf8(bytes.to_vec()).map_err(|e| {
        crate::Error::dataset(
            path,
            format!(
                "not UTF-8 text (byte {} is not UTF-8)",
                e.utf8_error().valid_up_to()
            ),
        )
    })
}
