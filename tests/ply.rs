//! PLY reading and writing: files written by other tools, every encoding and naming the reader
//! accepts, every broken input it must reject with a clear error, and exact round trips.
//!
//! Expected values for the real files were cross-checked by hand with Python's plyfile.

use std::path::{Path, PathBuf};

use aegis::data::{parse_ply, read_ply, read_ply_full, write_ply, Cloud, PlyFormat, ReadOptions};

const STRICT: ReadOptions = ReadOptions {
    drop_invalid: false,
};
const DROP: ReadOptions = ReadOptions { drop_invalid: true };

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// A fresh scratch folder for one test.
fn scratch(test: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("aegis-ply-{}-{test}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A PLY header: `elements` are (name, count, property lines such as "float x").
fn header(format: &str, elements: &[(&str, usize, &[&str])]) -> Vec<u8> {
    let mut h = format!("ply\nformat {format} 1.0\ncomment made by tests/ply.rs\n");
    for (name, count, props) in elements {
        h += &format!("element {name} {count}\n");
        for p in *props {
            h += &format!("property {p}\n");
        }
    }
    h += "end_header\n";
    h.into_bytes()
}

fn file(format: &str, elements: &[(&str, usize, &[&str])], body: &[u8]) -> Vec<u8> {
    let mut bytes = header(format, elements);
    bytes.extend_from_slice(body);
    bytes
}

/// Binary body builder in either byte order.
struct Body {
    little: bool,
    bytes: Vec<u8>,
}

impl Body {
    fn new(little: bool) -> Self {
        Body {
            little,
            bytes: Vec::new(),
        }
    }
    fn put<const N: usize>(&mut self, le: [u8; N], be: [u8; N]) -> &mut Self {
        self.bytes
            .extend_from_slice(if self.little { &le } else { &be });
        self
    }
    fn f32(&mut self, v: f32) -> &mut Self {
        self.put(v.to_le_bytes(), v.to_be_bytes())
    }
    fn f64(&mut self, v: f64) -> &mut Self {
        self.put(v.to_le_bytes(), v.to_be_bytes())
    }
    fn u8(&mut self, v: u8) -> &mut Self {
        self.put([v], [v])
    }
    fn u16(&mut self, v: u16) -> &mut Self {
        self.put(v.to_le_bytes(), v.to_be_bytes())
    }
    fn i32(&mut self, v: i32) -> &mut Self {
        self.put(v.to_le_bytes(), v.to_be_bytes())
    }
}

fn parse(bytes: &[u8]) -> aegis::Result<Cloud> {
    parse_ply(bytes, Path::new("mem.ply"), &STRICT).map(|p| p.cloud)
}

/// The error message for `bytes`, which must fail and must name the file.
fn problem(bytes: &[u8], opts: &ReadOptions) -> String {
    let err = parse_ply(bytes, Path::new("mem.ply"), opts).expect_err("this input must fail");
    assert!(
        matches!(err, aegis::Error::Ply { .. }),
        "not a Ply error: {err:?}"
    );
    let message = err.to_string();
    assert!(message.starts_with("mem.ply: "), "no file name: {message}");
    message
}

fn rgb(r: u8, g: u8, b: u8) -> [f32; 3] {
    [r, g, b].map(|c| f32::from(c) / 255.0)
}

// ---- files written by other tools ----

#[test]
fn open3d_ascii_file_with_double_coordinates() {
    let ply = read_ply_full(&fixture("redwood_frame0_raw_open3d_ascii.ply"), &STRICT).unwrap();
    let c = &ply.cloud;
    assert_eq!(ply.format, PlyFormat::Ascii);
    assert_eq!(c.len(), 20163);
    let d = |v: f64| v as f32;
    assert_eq!(c.points[0], [d(-0.438386), d(0.420005), d(0.965)]);
    assert_eq!(c.points[1000], [d(-0.846501), d(0.404273), d(1.49368)]);
    assert_eq!(c.points[20162], [d(-0.981326), d(0.0284981), d(2.602)]);
    let colours = c.colors.as_ref().unwrap();
    assert_eq!(colours[0], rgb(189, 143, 110));
    assert_eq!(colours[20162], rgb(233, 195, 184));
    assert!(c.labels.is_none());
    let (lo, hi) = c.bbox().unwrap();
    assert_eq!(lo, [d(-1.36644), d(-1.17087), d(0.961053)]);
    assert_eq!(hi, [d(1.03281), d(0.423518), d(2.702)]);
    let fields: Vec<String> = ply.fields.iter().map(|f| f.to_string()).collect();
    assert_eq!(
        fields,
        [
            "x:double",
            "y:double",
            "z:double",
            "red:uchar",
            "green:uchar",
            "blue:uchar"
        ]
    );
}

#[test]
fn plyfile_binary_little_endian_file() {
    let ply = read_ply_full(&fixture("scene9000_00_0_sub.ply"), &STRICT).unwrap();
    let c = &ply.cloud;
    assert_eq!(ply.format, PlyFormat::BinaryLittleEndian);
    assert_eq!(c.len(), 5378);
    assert_eq!(c.points[0], [0.51413256, 0.41308782, 0.9558]);
    assert_eq!(c.points[1000], [-0.8597889, 0.39991334, 1.561]);
    assert_eq!(c.points[5377], [-1.3149732, -0.5841466, 2.702]);
    let colours = c.colors.as_ref().unwrap();
    assert_eq!(colours[0], rgb(123, 86, 62));
    assert_eq!(colours[1000], rgb(253, 180, 143));
    let (lo, hi) = c.bbox().unwrap();
    assert_eq!(lo, [-1.3664399, -1.1682932, 0.9558]);
    assert_eq!(hi, [1.0429962, 0.42233008, 2.702]);
}

/// The layout Open3D writes for a raw frame: a comment, double x y z, uchar colours.
#[test]
fn open3d_style_binary_with_double_coordinates() {
    let mut body = Body::new(true);
    let points = [
        [-0.5494885611534118, -0.5993228459358215, 1.3769999742507935],
        [1e-3, 2.5, -7.0],
    ];
    for (p, c) in points.iter().zip([[146u8, 156, 165], [0, 255, 1]]) {
        body.f64(p[0])
            .f64(p[1])
            .f64(p[2])
            .u8(c[0])
            .u8(c[1])
            .u8(c[2]);
    }
    let props: &[&str] = &[
        "double x",
        "double y",
        "double z",
        "uchar red",
        "uchar green",
        "uchar blue",
    ];
    let bytes = file("binary_little_endian", &[("vertex", 2, props)], &body.bytes);
    let c = parse(&bytes).unwrap();
    assert_eq!(c.points, points.map(|p| p.map(|v| v as f32)).to_vec());
    assert_eq!(c.colors.unwrap(), vec![rgb(146, 156, 165), rgb(0, 255, 1)]);
}

/// An Open3D coloured mesh: normals, colours, then faces as lists; faces are read and ignored.
#[test]
fn mesh_with_normals_and_faces() {
    let vertex: &[&str] = &[
        "float x",
        "float y",
        "float z",
        "float nx",
        "float ny",
        "float nz",
        "uchar red",
        "uchar green",
        "uchar blue",
    ];
    let face: &[&str] = &["list uchar int vertex_indices"];
    let points = [
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.5],
        [1.0, 1.0, 0.25],
    ];
    let mut body = Body::new(true);
    for (i, p) in points.iter().enumerate() {
        body.f32(p[0])
            .f32(p[1])
            .f32(p[2])
            .f32(0.0)
            .f32(0.0)
            .f32(1.0);
        body.u8(10 * i as u8).u8(20).u8(30);
    }
    for tri in [[0, 1, 2], [1, 3, 2]] {
        body.u8(3).i32(tri[0]).i32(tri[1]).i32(tri[2]);
    }
    let bin = file(
        "binary_little_endian",
        &[("vertex", 4, vertex), ("face", 2, face)],
        &body.bytes,
    );
    let ascii_body = "0 0 0 0 0 1 0 20 30\n1 0 0 0 0 1 10 20 30\n0 1 0.5 0 0 1 20 20 30\n\
                      1 1 0.25 0 0 1 30 20 30\n3 0 1 2\n3 1 3 2\n";
    let ascii = file(
        "ascii",
        &[("vertex", 4, vertex), ("face", 2, face)],
        ascii_body.as_bytes(),
    );
    // Faces first: the vertex element is found wherever it is.
    let face_first_body = "3 0 1 2\n3 1 3 2\n0 0 0 0 0 1 0 20 30\n1 0 0 0 0 1 10 20 30\n\
                           0 1 0.5 0 0 1 20 20 30\n1 1 0.25 0 0 1 30 20 30\n";
    let face_first = file(
        "ascii",
        &[("face", 2, face), ("vertex", 4, vertex)],
        face_first_body.as_bytes(),
    );
    for bytes in [bin, ascii, face_first] {
        let c = parse(&bytes).unwrap();
        assert_eq!(c.points, points.to_vec());
        assert_eq!(c.colors.as_ref().unwrap()[3], rgb(30, 20, 30));
    }
}

// ---- encodings and namings ----

/// The same five points in all three encodings give bit-identical clouds.
#[test]
fn ascii_and_binary_encodings_read_identically() {
    let props: &[&str] = &[
        "float x",
        "float y",
        "float z",
        "uchar red",
        "uchar green",
        "uchar blue",
        "int class",
    ];
    let points = [
        [0.1f32, -2.75, 3.0e-7],
        [123.456, 0.0, -0.0],
        [1.0e6, -1.0e-3, 0.333_333_34],
        [-5.5, 6.25, 7.125],
        [9.87654, 1.0, 2.0],
    ];
    let colours = [
        [0u8, 128, 255],
        [1, 2, 3],
        [254, 253, 252],
        [77, 88, 99],
        [255, 255, 255],
    ];
    let labels = [0, -1, 40, 7, 123_456];
    let mut text = String::new();
    let mut le = Body::new(true);
    let mut be = Body::new(false);
    for i in 0..5 {
        let [x, y, z] = points[i];
        let [r, g, b] = colours[i];
        text += &format!("{x:e} {y} {z:e} {r} {g} {b} {}\n", labels[i]);
        for body in [&mut le, &mut be] {
            body.f32(x).f32(y).f32(z).u8(r).u8(g).u8(b).i32(labels[i]);
        }
    }
    let el = [("vertex", 5, props)];
    let from_ascii = parse(&file("ascii", &el, text.as_bytes())).unwrap();
    let from_le = parse(&file("binary_little_endian", &el, &le.bytes)).unwrap();
    let from_be = parse(&file("binary_big_endian", &el, &be.bytes)).unwrap();
    assert_eq!(from_ascii.points, points.to_vec());
    assert_eq!(from_ascii.labels.as_deref(), Some(&labels[..]));
    assert_eq!(from_ascii, from_le);
    assert_eq!(from_le, from_be);
}

#[test]
fn big_endian_doubles_with_float_colours_named_rgb() {
    let props: &[&str] = &[
        "double x", "double y", "double z", "float r", "float g", "float b",
    ];
    let mut body = Body::new(false);
    body.f64(1.5).f64(-2.0).f64(1e-9).f32(0.0).f32(0.5).f32(1.0);
    body.f64(3.0)
        .f64(4.0)
        .f64(5.0)
        .f32(0.25)
        .f32(0.75)
        .f32(0.125);
    let c = parse(&file(
        "binary_big_endian",
        &[("vertex", 2, props)],
        &body.bytes,
    ))
    .unwrap();
    assert_eq!(c.points, vec![[1.5, -2.0, 1e-9], [3.0, 4.0, 5.0]]);
    assert_eq!(
        c.colors.unwrap(),
        vec![[0.0, 0.5, 1.0], [0.25, 0.75, 0.125]]
    );
}

#[test]
fn diffuse_colour_names_and_ushort_colours() {
    let props: &[&str] = &[
        "float x",
        "float y",
        "float z",
        "ushort diffuse_red",
        "ushort diffuse_green",
        "ushort diffuse_blue",
    ];
    let c = parse(&file(
        "ascii",
        &[("vertex", 1, props)],
        b"1 2 3 65535 0 13107\n",
    ))
    .unwrap();
    assert_eq!(c.colors.unwrap(), vec![[1.0, 0.0, 13107.0 / 65535.0]]);
}

#[test]
fn label_names_and_integer_types() {
    let cases: [(&str, &[u8], Vec<i32>); 4] = [
        ("ushort label", b"0 0 0 65535\n1 1 1 3\n", vec![65535, 3]),
        (
            "int semantic",
            b"0 0 0 -7\n1 1 1 2147483647\n",
            vec![-7, i32::MAX],
        ),
        ("uchar class", b"0 0 0 255\n1 1 1 0\n", vec![255, 0]),
        ("char label", b"0 0 0 -128\n1 1 1 127\n", vec![-128, 127]),
    ];
    for (prop, body, want) in cases {
        let props: &[&str] = &["float x", "float y", "float z", prop];
        let c = parse(&file("ascii", &[("vertex", 2, props)], body)).unwrap();
        assert_eq!(c.labels.unwrap(), want, "{prop}");
        assert!(c.colors.is_none());
    }
    // Binary ushort semantic, big-endian.
    let props: &[&str] = &["float x", "float y", "float z", "ushort semantic"];
    let mut body = Body::new(false);
    body.f32(1.0).f32(2.0).f32(3.0).u16(40);
    let c = parse(&file(
        "binary_big_endian",
        &[("vertex", 1, props)],
        &body.bytes,
    ))
    .unwrap();
    assert_eq!(c.labels.unwrap(), vec![40]);
}

/// Alpha, normals, a lone `r` (could be a radius) and unknown scalars are tolerated.
#[test]
fn other_properties_are_ignored() {
    let props: &[&str] = &[
        "float nx",
        "float x",
        "float y",
        "float z",
        "uchar red",
        "uchar green",
        "uchar blue",
        "uchar alpha",
        "float r",
        "double intensity",
    ];
    let c = parse(&file(
        "ascii",
        &[("vertex", 1, props)],
        b"0.5 1 2 3 10 20 30 255 0.1 77.5\n",
    ))
    .unwrap();
    assert_eq!(c.points, vec![[1.0, 2.0, 3.0]]);
    assert_eq!(c.colors.unwrap(), vec![rgb(10, 20, 30)]);
}

/// PLY allows any name without whitespace; CloudCompare writes its scalar fields as
/// `scalar_<name>` with only the spaces replaced, which ply-rs-bw's grammar alone rejected.
#[test]
fn property_names_from_cloudcompare_and_others() {
    let props: &[&str] = &[
        "float x",
        "float y",
        "float z",
        "float scalar_Dip_(degrees)",
        "float sf.1",
        "int scalar_#points",
        "float 1st_return",
        "float scalar_Intensité",
        "list uchar int scalar_(list)",
    ];
    let bytes = file(
        "ascii",
        &[("vertex", 2, props)],
        b"1 2 3 0.5 1 2 0.1 9 2 7 8\n4 5 6 0.5 1 2 0.1 9 0\n",
    );
    let ply = parse_ply(&bytes, Path::new("mem.ply"), &STRICT).unwrap();
    assert_eq!(ply.cloud.points, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
    let names: Vec<&str> = ply.fields.iter().map(|f| f.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "x",
            "y",
            "z",
            "scalar_Dip_(degrees)",
            "sf.1",
            "scalar_#points",
            "1st_return",
            "scalar_Intensité",
            "scalar_(list)"
        ]
    );
    // The same in binary, where the names decide nothing about the layout but must parse.
    let mut body = Body::new(true);
    body.f32(1.0).f32(2.0).f32(3.0).f32(0.5);
    let props: &[&str] = &[
        "float x",
        "float y",
        "float z",
        "float scalar_Dip_(degrees)",
    ];
    let c = parse(&file(
        "binary_little_endian",
        &[("vertex", 1, props)],
        &body.bytes,
    ))
    .unwrap();
    assert_eq!(c.points, vec![[1.0, 2.0, 3.0]]);
    // And an error about the vertex element names them as the file does.
    let props: &[&str] = &["float x", "float y", "float sf.1"];
    let msg = problem(&file("ascii", &[("vertex", 1, props)], b"1 2 3\n"), &STRICT);
    assert!(msg.contains("its properties: x, y, sf.1"), "{msg}");
}

/// Header lines ply-rs-bw took without a word, or answered with its own Debug text.
#[test]
fn header_mistakes_in_words() {
    let body = "element vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n";
    let case = |head: &str| problem(format!("ply\n{head}{body}").as_bytes(), &STRICT);
    for version in ["2.0", "0.9", "1.1"] {
        let msg = case(&format!("format ascii {version}\n"));
        assert!(
            msg.contains(&format!(
                "line 2: format version {version}: aegis reads PLY 1.0"
            )),
            "{msg}"
        );
    }
    let msg = case("format ascii 1.0\nformat binary_little_endian 1.0\n");
    assert!(msg.contains("line 3: a second format line"), "{msg}");
    assert!(!msg.contains("Version"), "{msg}");
    let msg = case("format utf8 1.0\n");
    assert!(msg.contains("format utf8: PLY bodies are ascii"), "{msg}");
    let msg = case("format ascii 1.0\nproperty float w\n");
    assert!(
        msg.contains("line 3: property float w comes before any element line"),
        "{msg}"
    );
    assert!(!msg.contains("PropertyDef"), "{msg}");
    let lists = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n\
                 property float z\nelement face 1\nproperty list float int vertex_indices\n\
                 end_header\n1 2 3\n2.0 0 1\n";
    let msg = problem(lists.as_bytes(), &STRICT);
    assert!(
        msg.contains("line 8: list property vertex_indices has length type float"),
        "{msg}"
    );
    // A binary file whose end_header ends the file without a line break.
    let msg = problem(
        b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nend_header",
        &STRICT,
    );
    assert!(msg.contains("end_header must end its line"), "{msg}");
    let mut glued =
        b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nend_header"
            .to_vec();
    glued.extend_from_slice(&[0, 0, 0x0a, 0x3f]);
    let msg = problem(&glued, &STRICT);
    assert!(
        msg.contains("line 5: end_header must end its line (other bytes follow it"),
        "{msg}"
    );
    let msg = problem(
        b"ply\rformat ascii 1.0\relement vertex 1\rproperty float x\rend_header\r1\r",
        &STRICT,
    );
    assert!(
        msg.contains("lines end with a lone carriage return"),
        "{msg}"
    );
    // Latin-1 in a comment is free text (rply reads it); in a property line it is an error.
    let mut latin = b"ply\nformat ascii 1.0\ncomment caf\xe9 \xff\xfe\n".to_vec();
    latin.extend_from_slice(body.as_bytes());
    assert_eq!(parse(&latin).unwrap().points, vec![[1.0, 2.0, 3.0]]);
    let bad = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float caf\xe9\nend_header\n1\n";
    let msg = problem(bad, &STRICT);
    assert!(
        msg.contains("line 4: not text (a byte that is not UTF-8 at column 19)"),
        "{msg}"
    );
}

/// Doubles far from the origin (a georeferenced scan) lose more than a millimetre in float32:
/// an error that says so, not a cloud whose points moved by up to 3 cm.
#[test]
fn doubles_that_float32_cannot_hold_are_refused() {
    let doubles: &[&str] = &["double x", "double y", "double z"];
    let mut body = Body::new(true);
    body.f64(500_000.0)
        .f64(5_000_000.0)
        .f64(100.0)
        .f64(500_000.95)
        .f64(5_000_000.95)
        .f64(100.05);
    let el = [("vertex", 2, doubles)];
    let msg = problem(&file("binary_little_endian", &el, &body.bytes), &STRICT);
    assert!(
        msg.contains("point 1 has coordinate 500000.95, which float32 (what aegis computes in) holds only as 500000.94")
            && msg.contains("subtract its centre"),
        "{msg}"
    );
    // The same cloud near the origin reads exactly as float32 would hold it.
    let mut body = Body::new(true);
    body.f64(0.0)
        .f64(0.0)
        .f64(100.0)
        .f64(0.95)
        .f64(0.95)
        .f64(100.05);
    let c = parse(&file("binary_little_endian", &el, &body.bytes)).unwrap();
    assert_eq!(c.points[1], [0.95, 0.95, 100.05]);
}

/// An ascii file may write more digits than its declared float holds: the same check as for
/// doubles, on the text's own value, instead of points 2 cm apart read as one.
#[test]
fn ascii_floats_whose_text_float32_cannot_hold_are_refused() {
    let floats: &[&str] = &["float x", "float y", "float z"];
    let el = [("vertex", 2, floats)];
    let msg = problem(
        &file("ascii", &el, b"1000000.01 0 0\n1000000.03 0 0\n"),
        &STRICT,
    );
    assert!(
        msg.contains("property x: 1000000.01 is declared float, which holds it only as 1000000")
            && msg.contains("subtract its centre"),
        "{msg}"
    );
    // Digits past float32's precision near the origin read as the binary path would.
    let c = parse(&file("ascii", &el, b"0.95000001 0 0\n3.25 0 0\n")).unwrap();
    assert_eq!(c.points[0], [0.95, 0.0, 0.0]);
}

/// A FIFO or a device is not read (it would block, or never end), nor a folder.
#[cfg(unix)]
#[test]
fn only_regular_files_are_read() {
    let msg = read_ply(Path::new("/dev/zero"), &STRICT)
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("/dev/zero: cannot read the file: it is not a regular file"),
        "{msg}"
    );
    let dir = scratch("folder");
    let msg = read_ply(&dir, &STRICT).unwrap_err().to_string();
    assert!(msg.contains("it is a folder"), "{msg}");
    // Opening a FIFO blocks until a writer comes: the test would hang, not fail, if it did.
    let fifo = dir.join("fifo.ply");
    let made = std::process::Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap();
    assert!(made.success());
    let msg = read_ply(&fifo, &STRICT).unwrap_err().to_string();
    assert!(msg.contains("it is not a regular file"), "{msg}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn windows_line_endings_and_blank_lines() {
    let bytes = b"ply\r\nformat ascii 1.0\r\nelement vertex 2\r\nproperty float x\r\n\
                  property float y\r\nproperty float z\r\nend_header\r\n1 2 3\r\n\r\n4 5 6\r\n";
    let c = parse(bytes).unwrap();
    assert_eq!(c.points, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
}

// ---- broken input ----

#[test]
fn missing_file() {
    let path = fixture("does_not_exist.ply");
    let err = read_ply(&path, &STRICT).unwrap_err().to_string();
    assert!(err.contains("does_not_exist.ply"), "{err}");
    assert!(err.contains("cannot read the file"), "{err}");
}

#[test]
fn broken_fixture_files() {
    let cases = [
        ("broken_not_ply.ply", "not a PLY file"),
        (
            "broken_no_vertex.ply",
            "no vertex element: the header declares only face",
        ),
        ("broken_no_xyz.ply", "has no z coordinate"),
        ("broken_zero_points.ply", "no points"),
        (
            "broken_extra_lines.ply",
            "line 10: more data than the header's element counts describe",
        ),
        (
            "broken_nan.ply",
            "3 points have NaN or infinite coordinates; drop them first: `aegis subsample IN.ply OUT.ply --drop-invalid` writes the cloud without them, grid-subsampled at 0.04 m as ScanNetPR's clouds are (`extract`, `pyramid` and `info` take --drop-invalid too)",
        ),
        ("broken_truncated_binary.ply", "truncated body"),
    ];
    for (name, want) in cases {
        let err = read_ply(&fixture(name), &STRICT).unwrap_err().to_string();
        assert!(err.contains(name), "{err}");
        assert!(err.contains(want), "{name}: {err}");
    }
}

#[test]
fn not_a_ply_header() {
    for bytes in [
        &b""[..],
        b"plyx\n",
        b"\x00\x01\x02",
        b"PLY\nformat ascii 1.0\n",
    ] {
        assert!(problem(bytes, &STRICT).contains("not a PLY file"));
    }
    let no_end = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n";
    assert!(problem(no_end, &STRICT).contains("bad PLY header"));
    let garbage = b"ply\nformat ascii 1.0\nelement vertex 1\nwhat is this\nend_header\n";
    assert!(problem(garbage, &STRICT).contains("bad PLY header"));
    let no_format = b"ply\nelement vertex 1\nproperty float x\nend_header\n1\n";
    assert!(problem(no_format, &STRICT).contains("bad PLY header"));
    // The line the header parser stopped at, in words, not the grammar's Debug text.
    let two_names = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x y\nend_header\n1\n";
    let p = problem(two_names, &STRICT);
    assert!(
        p.contains("Line 4: cannot parse 'property float x y") && p.contains("at column 18"),
        "{p}"
    );
    assert!(!p.contains("ParseError") && !p.contains("LineCol"), "{p}");
}

#[test]
fn duplicate_names_are_rejected() {
    let props: &[&str] = &["float x", "float y", "float z", "float x"];
    let bytes = file("ascii", &[("vertex", 1, props)], b"1 2 3 4\n");
    assert!(problem(&bytes, &STRICT).contains("declared twice"));
}

#[test]
fn missing_coordinates_are_named() {
    let props: &[&str] = &["float y", "uchar red"];
    let msg = problem(&file("ascii", &[("vertex", 1, props)], b"1 2\n"), &STRICT);
    assert!(
        msg.contains("no x, z coordinate (its properties: y, red)"),
        "{msg}"
    );
    let list_x: &[&str] = &["list uchar float x", "float y", "float z"];
    let msg = problem(
        &file("ascii", &[("vertex", 1, list_x)], b"1 0 2 3\n"),
        &STRICT,
    );
    assert!(msg.contains("vertex property x is a list"), "{msg}");
}

#[test]
fn truncated_bodies() {
    let props: &[&str] = &["float x", "float y", "float z"];
    let el = [("vertex", 3, props)];
    let msg = problem(&file("ascii", &el, b"1 2 3\n4 5 6\n"), &STRICT);
    assert!(
        msg.contains("truncated body: element vertex has 2 of the 3 lines"),
        "{msg}"
    );
    let msg = problem(&file("ascii", &el, b"1 2 3\n4 5 6\n7 8\n"), &STRICT);
    assert!(
        msg.contains("line 11: the line ends before property z"),
        "{msg}"
    );
    let full = Body::new(true).f32(1.0).f32(2.0).f32(3.0).bytes.repeat(3);
    for cut in [0, 1, 35] {
        let msg = problem(&file("binary_little_endian", &el, &full[..cut]), &STRICT);
        assert!(msg.contains(&format!("truncated body: the header describes at least 36 bytes of data, the file has {cut}")), "{msg}");
    }
    // A list element's length is only known while reading: the truncation shows up there.
    let face: &[&str] = &["list uchar int vertex_indices"];
    let mut body = Body::new(true);
    body.bytes.extend_from_slice(&full);
    body.u8(3).i32(0).i32(1);
    let msg = problem(
        &file(
            "binary_little_endian",
            &[("vertex", 3, props), ("face", 1, face)],
            &body.bytes,
        ),
        &STRICT,
    );
    assert!(msg.contains("truncated body"), "{msg}");
}

#[test]
fn counts_that_disagree_with_the_body() {
    let props: &[&str] = &["float x", "float y", "float z"];
    let el = [("vertex", 1, props)];
    let msg = problem(&file("ascii", &el, b"1 2 3\n4 5 6\n"), &STRICT);
    assert!(
        msg.contains("line 10: more data than the header's element counts describe"),
        "{msg}"
    );
    let msg = problem(&file("ascii", &el, b"1 2 3 4\n"), &STRICT);
    assert!(
        msg.contains("1 more values than the vertex element's properties describe"),
        "{msg}"
    );
    let body = Body::new(true)
        .f32(1.0)
        .f32(2.0)
        .f32(3.0)
        .f32(4.0)
        .bytes
        .clone();
    let msg = problem(&file("binary_little_endian", &el, &body), &STRICT);
    assert!(
        msg.contains("the body has 4 bytes more than the header's element counts describe"),
        "{msg}"
    );
    let face: &[&str] = &["list uchar int vertex_indices"];
    let msg = problem(
        &file(
            "ascii",
            &[("vertex", 1, props), ("face", 1, face)],
            b"1 2 3\n3 0 0\n",
        ),
        &STRICT,
    );
    assert!(
        msg.contains("line 12: the line ends before property vertex_indices"),
        "{msg}"
    );
}

#[test]
fn bad_values() {
    let props: &[&str] = &[
        "float x",
        "float y",
        "float z",
        "uchar red",
        "uchar green",
        "uchar blue",
    ];
    let el = [("vertex", 1, props)];
    let msg = problem(&file("ascii", &el, b"1 2 three 0 0 0\n"), &STRICT);
    assert!(
        msg.contains("property z: \"three\" is not a float"),
        "{msg}"
    );
    let msg = problem(&file("ascii", &el, b"1 2 3 0 256 0\n"), &STRICT);
    assert!(
        msg.contains("property green: 256 is out of range for uchar"),
        "{msg}"
    );
    let float_rgb: &[&str] = &[
        "float x",
        "float y",
        "float z",
        "float red",
        "float green",
        "float blue",
    ];
    let msg = problem(
        &file("ascii", &[("vertex", 1, float_rgb)], b"1 2 3 255 0 0\n"),
        &STRICT,
    );
    assert!(msg.contains("outside [0, 1]"), "{msg}");
    let float_label: &[&str] = &["float x", "float y", "float z", "float label"];
    let msg = problem(
        &file("ascii", &[("vertex", 1, float_label)], b"1 2 3 4\n"),
        &STRICT,
    );
    assert!(msg.contains("labels must be an integer type"), "{msg}");
    let uint_class: &[&str] = &["float x", "float y", "float z", "uint class"];
    let msg = problem(
        &file("ascii", &[("vertex", 1, uint_class)], b"1 2 3 4294967295\n"),
        &STRICT,
    );
    assert!(
        msg.contains("does not fit in a 32-bit signed integer"),
        "{msg}"
    );
    let int_rgb: &[&str] = &[
        "float x",
        "float y",
        "float z",
        "int red",
        "int green",
        "int blue",
    ];
    let msg = problem(
        &file("ascii", &[("vertex", 1, int_rgb)], b"1 2 3 4 5 6\n"),
        &STRICT,
    );
    assert!(msg.contains("colour property red has type int"), "{msg}");
}

#[test]
fn zero_points_and_empty_elements() {
    let props: &[&str] = &["float x", "float y", "float z"];
    let msg = problem(
        &file("binary_little_endian", &[("vertex", 0, props)], b""),
        &STRICT,
    );
    assert!(
        msg.contains("no points: the vertex element has count 0"),
        "{msg}"
    );
    // A huge element without properties would otherwise spin through billions of empty entries.
    let bytes = file(
        "binary_little_endian",
        &[("vertex", 1, props), ("nothing", 4_000_000_000, &[])],
        &[0; 12],
    );
    assert!(problem(&bytes, &STRICT)
        .contains("element nothing has 4000000000 entries but no properties"));
    // Counts whose body size overflows are refused before any reading.
    let big = file(
        "binary_little_endian",
        &[("vertex", usize::MAX / 2, props)],
        &[0; 12],
    );
    assert!(problem(&big, &STRICT).contains("impossibly large"));
}

#[test]
fn nan_and_infinite_coordinates() {
    let props: &[&str] = &["float x", "float y", "float z", "ushort label"];
    let el = [("vertex", 4, props)];
    let text = b"0 0 0 1\nnan 1 1 2\n2 -inf 2 3\n3 3 3 4\n";
    let msg = problem(&file("ascii", &el, text), &STRICT);
    assert!(
        msg.ends_with(
            "2 points have NaN or infinite coordinates; drop them first: `aegis subsample IN.ply OUT.ply --drop-invalid` writes the cloud without them, grid-subsampled at 0.04 m as ScanNetPR's clouds are (`extract`, `pyramid` and `info` take --drop-invalid too)"
        ),
        "{msg}"
    );
    let ply = parse_ply(&file("ascii", &el, text), Path::new("mem.ply"), &DROP).unwrap();
    assert_eq!(ply.dropped, 2);
    assert_eq!(ply.cloud.points, vec![[0.0, 0.0, 0.0], [3.0, 3.0, 3.0]]);
    assert_eq!(ply.cloud.labels.unwrap(), vec![1, 4]);
    // Binary NaN, and a double too large for f32, are invalid too.
    let doubles: &[&str] = &["double x", "double y", "double z"];
    let mut body = Body::new(true);
    body.f64(f64::NAN)
        .f64(0.0)
        .f64(0.0)
        .f64(1e300)
        .f64(0.0)
        .f64(0.0);
    let bytes = file(
        "binary_little_endian",
        &[("vertex", 2, doubles)],
        &body.bytes,
    );
    let msg = problem(&bytes, &STRICT);
    assert!(msg.contains("2 points have NaN"), "{msg}");
    let msg = problem(&bytes, &DROP);
    assert!(
        msg.contains("no points left after dropping all 2 with NaN or infinite coordinates"),
        "{msg}"
    );
    let one = file("ascii", &[("vertex", 1, doubles)], b"inf 0 0\n");
    assert!(problem(&one, &STRICT).contains("1 point has NaN or infinite coordinates"));
}

/// Every prefix of a valid file, and every single-byte corruption of its header, is an error
/// or a cloud, never a panic (the fuzz target does this at scale).
#[test]
fn prefixes_and_corruptions_never_panic() {
    let bytes = std::fs::read(fixture("scene9000_00_0_sub.ply")).unwrap();
    let head = &bytes[..400];
    // parse_ply turns a panic into an error, so look for that error rather than a crash.
    let no_panic = |bytes: &[u8]| match parse(bytes) {
        Err(e) => assert!(!e.to_string().contains("panicked"), "{e}"),
        Ok(c) => assert!(!c.is_empty()),
    };
    for cut in 0..head.len() {
        assert!(parse(&head[..cut]).is_err());
        no_panic(&head[..cut]);
    }
    for i in 0..200 {
        for v in [b'0', b'\n', b' ', 0xff, b'9'] {
            let mut broken = bytes.clone();
            broken[i] = v;
            no_panic(&broken);
        }
    }
}

// ---- writing ----

fn sample_cloud(n: usize, colours: bool, labels: bool) -> Cloud {
    let mut rng = aegis::rng::Rng::new(7);
    Cloud {
        points: (0..n)
            .map(|_| {
                [
                    rng.range(-10.0, 10.0) as f32,
                    rng.normal() as f32,
                    rng.f32(),
                ]
            })
            .collect(),
        colors: colours.then(|| {
            (0..n)
                .map(|_| [0u8; 3].map(|_| rng.below(256) as f32 / 255.0))
                .collect()
        }),
        labels: labels.then(|| (0..n).map(|_| rng.below(41) as i32 - 1).collect()),
    }
}

#[test]
fn write_then_read_is_exact() {
    let dir = scratch("roundtrip");
    for (colours, labels) in [(true, true), (true, false), (false, true), (false, false)] {
        let cloud = sample_cloud(1000, colours, labels);
        let path = dir.join(format!("c{colours}{labels}.ply"));
        write_ply(&path, &cloud).unwrap();
        let back = read_ply_full(&path, &STRICT).unwrap();
        assert_eq!(back.cloud, cloud);
        assert_eq!(back.format, PlyFormat::BinaryLittleEndian);
        let bytes = std::fs::read(&path).unwrap();
        let header_len = bytes
            .windows(11)
            .position(|w| w == b"end_header\n")
            .unwrap()
            + 11;
        let per_point = 12 + if colours { 3 } else { 0 } + if labels { 4 } else { 0 };
        assert_eq!(bytes.len() - header_len, 1000 * per_point);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn written_header_is_the_scannetpr_layout() {
    let dir = scratch("layout");
    let path = dir.join("one.ply");
    let cloud = Cloud {
        points: vec![[1.0, 2.0, 3.0]],
        colors: Some(vec![[1.0, 0.0, 0.5]]),
        labels: Some(vec![-1]),
    };
    write_ply(&path, &cloud).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let text = String::from_utf8_lossy(&bytes);
    let header_end = text.find("end_header\n").unwrap() + "end_header\n".len();
    assert_eq!(
        &text[..header_end],
        "ply\nformat binary_little_endian 1.0\ncomment written by aegis\nelement vertex 1\n\
         property float x\nproperty float y\nproperty float z\nproperty uchar red\n\
         property uchar green\nproperty uchar blue\nproperty int class\nend_header\n"
    );
    let mut body = Body::new(true);
    body.f32(1.0)
        .f32(2.0)
        .f32(3.0)
        .u8(255)
        .u8(0)
        .u8(128)
        .i32(-1);
    assert_eq!(&bytes[header_end..], &body.bytes[..]);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn write_is_atomic_and_replaces() {
    let dir = scratch("atomic");
    let path = dir.join("cloud.ply");
    write_ply(&path, &sample_cloud(10, true, false)).unwrap();
    let second = sample_cloud(20, false, true);
    write_ply(&path, &second).unwrap();
    assert_eq!(read_ply(&path, &STRICT).unwrap(), second);
    let names: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names, ["cloud.ply"], "a temporary file was left behind");
    let nowhere = dir.join("no/such/folder/cloud.ply");
    assert!(write_ply(&nowhere, &second).is_err());
    let mut ragged = second.clone();
    ragged.labels.as_mut().unwrap().pop();
    let err = write_ply(&dir.join("ragged.ply"), &ragged)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("the cloud has 20 points but 19 labels"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
