//! PLY input and output.
//!
//! Reads what the usual tools write (Python's plyfile, Open3D, PCL, CloudCompare): ascii, binary
//! little- and big-endian; coordinates of any scalar type (float or double in practice); colour
//! as `red/green/blue`, `r/g/b` or `diffuse_red/...`, uchar or ushort (scaled to [0, 1]) or float
//! in [0, 1]; an optional integer label named `class`, `label` or `semantic`. Other elements
//! (faces) and other properties (normals, alpha) are parsed and ignored.
//!
//! The header and binary bodies go through ply-rs-bw. The header's lines are checked here first
//! (version 1.0, one format line, text, integer list lengths) and property names that PLY
//! allows but ply-rs-bw's grammar does not (`scalar_Dip_(degrees)`, `sf.1`) are renamed for it
//! and reported as the file writes them. Ascii bodies are tokenised here because
//! ply-rs-bw's ascii grammar rejects `nan` and `inf`, which real writers emit and which must be
//! reported as invalid coordinates rather than as a syntax error.
//!
//! Every problem with a file is an [`Error::Ply`] naming the file; nothing here panics on bad
//! input (and a panic inside the parser is caught and turned into an error as a last defence).

use std::fmt;
use std::io::{BufWriter, Write};
use std::panic::{self, AssertUnwindSafe};
use std::path::Path;

use ply_rs_bw::parser::{Parser, Reader};
use ply_rs_bw::ply::{
    ElementDef, Encoding, Header, PropertyAccess, PropertyAccessResult, PropertyType, ScalarType,
};

use crate::data::Cloud;
use crate::{Error, Result};

/// How [`read_ply`] treats points it cannot use.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ReadOptions {
    /// Drop points with NaN or infinite coordinates instead of failing (`--drop-invalid`).
    pub drop_invalid: bool,
}

/// A cloud read from a PLY file, with what the header said about it (for `aegis info`).
#[derive(Clone, Debug, PartialEq)]
pub struct PlyCloud {
    /// The points, colours and labels.
    pub cloud: Cloud,
    /// The vertex element's properties, in file order.
    pub fields: Vec<PlyField>,
    /// The body encoding.
    pub format: PlyFormat,
    /// Points dropped for NaN or infinite coordinates (non-zero only with `drop_invalid`).
    pub dropped: usize,
}

/// One property of the vertex element: its name and its PLY type.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PlyField {
    /// Property name as written in the header.
    pub name: String,
    /// Type in PLY's canonical spelling: `float`, `uchar`, `list<uchar,int>`, ...
    pub ty: String,
}

impl fmt::Display for PlyField {
    /// `name:type`, e.g. `x:float`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}:{}", self.name, self.ty)
    }
}

/// The body encoding named on the header's `format` line.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PlyFormat {
    /// `format ascii 1.0`.
    Ascii,
    /// `format binary_little_endian 1.0`.
    BinaryLittleEndian,
    /// `format binary_big_endian 1.0`.
    BinaryBigEndian,
}

impl fmt::Display for PlyFormat {
    /// The header spelling, e.g. `binary_little_endian`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            PlyFormat::Ascii => "ascii",
            PlyFormat::BinaryLittleEndian => "binary_little_endian",
            PlyFormat::BinaryBigEndian => "binary_big_endian",
        })
    }
}

/// Reads the cloud in the PLY file at `path`.
pub fn read_ply(path: &Path, opts: &ReadOptions) -> Result<Cloud> {
    Ok(read_ply_full(path, opts)?.cloud)
}

/// Reads the PLY file at `path`, keeping the header summary ([`PlyCloud`]).
///
/// Only a regular file is read (a FIFO or a device such as `/dev/zero` would block or never
/// end), and only once its first bytes say PLY: a large file of another kind is not loaded.
pub fn read_ply_full(path: &Path, opts: &ReadOptions) -> Result<PlyCloud> {
    use std::io::Read;
    let cannot = |e: std::io::Error| Error::ply(path, format!("cannot read the file: {e}"));
    // Asked before opening: opening a FIFO blocks until something writes to it.
    let meta = std::fs::metadata(path).map_err(cannot)?;
    if !meta.is_file() {
        let what = if meta.is_dir() {
            "a folder"
        } else {
            "not a regular file"
        };
        return Err(Error::ply(
            path,
            format!("cannot read the file: it is {what}"),
        ));
    }
    let mut file = std::fs::File::open(path).map_err(cannot)?;
    let mut bytes = Vec::new();
    (&mut file)
        .take(4)
        .read_to_end(&mut bytes)
        .map_err(cannot)?;
    if starts_as_ply(&bytes) {
        bytes.reserve(meta.len() as usize);
        file.read_to_end(&mut bytes).map_err(cannot)?;
    }
    parse_ply(&bytes, path, opts)
}

/// Parses a whole PLY file held in memory; `name` is the path used in error messages.
///
/// This is the entry point of the fuzz target: it must return an error, never panic.
pub fn parse_ply(bytes: &[u8], name: &Path, opts: &ReadOptions) -> Result<PlyCloud> {
    // A panic in the parser must not take the caller down with it; it is a bug, reported as one.
    match panic::catch_unwind(AssertUnwindSafe(|| parse_unguarded(bytes, name, opts))) {
        Ok(result) => result,
        Err(payload) => {
            let what = payload
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_default();
            Err(Error::ply(
                name,
                format!("the PLY parser panicked ({what}); this is a bug in aegis, please report it with the file"),
            ))
        }
    }
}

fn parse_unguarded(bytes: &[u8], name: &Path, opts: &ReadOptions) -> Result<PlyCloud> {
    let parsed = parse_header(bytes).map_err(|problem| Error::ply(name, problem))?;
    // Messages name properties as the file does, not as renamed for ply-rs-bw.
    let fail = |problem: String| {
        let problem = parsed
            .renamed
            .iter()
            .rev()
            .fold(problem, |p, (new, old)| p.replace(new.as_str(), old));
        Error::ply(name, problem)
    };
    let (header, body) = (&parsed.header, parsed.body);
    let vertex = header
        .elements
        .get("vertex")
        .ok_or_else(|| fail(no_vertex_problem(header)))?;
    let layout = VertexLayout::new(vertex).map_err(fail)?;
    if vertex.count == 0 {
        return Err(fail("no points: the vertex element has count 0".into()));
    }
    let rows = match header.encoding {
        Encoding::Ascii => read_ascii_body(body, header, parsed.lines),
        _ => read_binary_body(body, header),
    }
    .map_err(fail)?;
    let (cloud, dropped) = rows_to_cloud(&rows, &layout, opts).map_err(fail)?;
    Ok(PlyCloud {
        cloud,
        fields: vertex
            .properties
            .values()
            .map(|p| PlyField {
                name: parsed.original(&p.name).to_string(),
                ty: type_name(&p.data_type),
            })
            .collect(),
        format: match header.encoding {
            Encoding::Ascii => PlyFormat::Ascii,
            Encoding::BinaryLittleEndian => PlyFormat::BinaryLittleEndian,
            Encoding::BinaryBigEndian => PlyFormat::BinaryBigEndian,
        },
        dropped,
    })
}

fn no_vertex_problem(header: &Header) -> String {
    let names: Vec<&str> = header.elements.keys().map(String::as_str).collect();
    if names.is_empty() {
        "no vertex element: the header declares no elements".into()
    } else {
        format!(
            "no vertex element: the header declares only {}",
            names.join(", ")
        )
    }
}

/// What [`parse_header`] found: the header, where the body starts and how the header was
/// rewritten for ply-rs-bw.
struct ParsedHeader<'a> {
    header: Header,
    body: &'a [u8],
    /// Lines of the header, `end_header` included (ascii line numbers count on from them).
    lines: usize,
    /// Property names the header grammar of ply-rs-bw rejects, as renamed for it: (the name
    /// ply-rs-bw knows, the name in the file).
    renamed: Vec<(String, String)>,
}

impl ParsedHeader<'_> {
    /// A property's name as the file writes it.
    fn original<'n>(&'n self, name: &'n str) -> &'n str {
        self.renamed
            .iter()
            .find(|(new, _)| new == name)
            .map_or(name, |(_, old)| old)
    }
}

/// Whether `bytes` begin with PLY's magic line `ply`.
fn starts_as_ply(bytes: &[u8]) -> bool {
    bytes.starts_with(b"ply") && matches!(bytes.get(3), Some(b'\n' | b'\r' | b' ' | b'\t'))
}

/// Characters ply-rs-bw's header grammar takes in a name; PLY itself allows any but whitespace
/// (CloudCompare writes scalar fields as `scalar_Dip_(degrees)`).
fn grammar_name(name: &str) -> bool {
    let mut bytes = name.bytes();
    bytes
        .next()
        .is_some_and(|b| b.is_ascii_alphabetic() || b == b'_')
        && bytes.all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
}

/// Integer types PLY (and ply-rs-bw) name; a list's length must be one of them.
const INTEGER_TYPES: [&str; 12] = [
    "char", "uchar", "short", "ushort", "int", "uint", "int8", "uint8", "int16", "uint16", "int32",
    "uint32",
];

/// Parses the header: the lines up to `end_header` are checked here (version 1.0, one format
/// line, properties inside elements, integer list lengths, text) and renamed where ply-rs-bw's
/// grammar is narrower than PLY's, then parsed by ply-rs-bw.
fn parse_header(bytes: &[u8]) -> std::result::Result<ParsedHeader<'_>, String> {
    if !starts_as_ply(bytes) {
        return Err("not a PLY file: it does not start with the line `ply`".into());
    }
    let bad = |line: usize, what: String| format!("bad PLY header: line {line}: {what}");
    let mut text = String::new();
    let mut renamed = Vec::new();
    let (mut formats, mut in_element) = (0, false);
    let mut rest = bytes;
    let mut number = 0;
    let body = loop {
        number += 1;
        let Some(end) = rest.iter().position(|&b| b == b'\n') else {
            return Err(if rest.starts_with(b"end_header") {
                "bad PLY header: end_header must end its line (no line break follows it)".into()
            } else if number == 1 && rest.contains(&b'\r') {
                "bad PLY header: its lines end with a lone carriage return (old Mac OS); aegis \
                 reads lines that end with \\n or \\r\\n"
                    .into()
            } else {
                "bad PLY header: it has no end_header line".into()
            });
        };
        let raw = &rest[..end];
        rest = &rest[end + 1..];
        let raw = raw.strip_suffix(b"\r").unwrap_or(raw);
        if raw.starts_with(b"end_header") && raw.trim_ascii_end() != b"end_header" {
            return Err(bad(
                number,
                "end_header must end its line (other bytes follow it before the line break)".into(),
            ));
        }
        let first = raw.split(u8::is_ascii_whitespace).find(|w| !w.is_empty());
        let decoded = match std::str::from_utf8(raw) {
            Ok(line) => line.to_string(),
            // Comments are free text: writers put Latin-1 in them (rply reads that).
            Err(_) if matches!(first, Some(b"comment" | b"obj_info")) => "comment".to_string(),
            Err(e) => {
                return Err(bad(
                    number,
                    format!(
                        "not text (a byte that is not UTF-8 at column {})",
                        e.valid_up_to() + 1
                    ),
                ))
            }
        };
        let words: Vec<&str> = decoded.split_ascii_whitespace().collect();
        let mut line = decoded.clone();
        match words.as_slice() {
            ["end_header"] => {
                text += "end_header\n";
                break rest;
            }
            ["format", encoding, version, ..] => {
                formats += 1;
                if formats > 1 {
                    return Err(bad(number, "a second format line".into()));
                }
                if !["ascii", "binary_little_endian", "binary_big_endian"].contains(encoding) {
                    return Err(bad(
                        number,
                        format!(
                            "format {encoding}: PLY bodies are ascii, binary_little_endian or \
                             binary_big_endian"
                        ),
                    ));
                }
                let numbers: Vec<Option<u64>> =
                    version.split('.').map(|n| n.parse().ok()).collect();
                if numbers != [Some(1), Some(0)] {
                    return Err(bad(
                        number,
                        format!("format version {version}: aegis reads PLY 1.0"),
                    ));
                }
            }
            ["element", ..] => in_element = true,
            ["property", rest @ ..] => {
                if !in_element {
                    return Err(bad(
                        number,
                        format!("property {} comes before any element line", rest.join(" ")),
                    ));
                }
                if let ["list", count, _, _] = rest {
                    if !INTEGER_TYPES.contains(count) {
                        return Err(bad(
                            number,
                            format!(
                                "list property {} has length type {count}; list lengths are \
                                 integers",
                                rest[3]
                            ),
                        ));
                    }
                }
                if let Some(name) = rest.last().filter(|n| !grammar_name(n)) {
                    let new = format!("aegis_renamed_property_{}", renamed.len());
                    line = format!("property {} {new}", rest[..rest.len() - 1].join(" "));
                    renamed.push((new, name.to_string()));
                }
            }
            _ => {}
        }
        text += &line;
        text += "\n";
    };
    let mut reader = Reader::new(text.as_bytes());
    let header = Parser::<Ignore>::new()
        .read_header(&mut reader)
        .map_err(|e| format!("bad PLY header: {}", header_message(&e.to_string())))?;
    check_unique_names(&header, &text)?;
    if let Some(e) = header
        .elements
        .values()
        .find(|e| e.count > 0 && e.properties.is_empty())
    {
        return Err(format!(
            "bad PLY header: element {} has {} entries but no properties",
            e.name, e.count
        ));
    }
    Ok(ParsedHeader {
        header,
        body,
        lines: number,
        renamed,
    })
}

/// ply-rs-bw keeps elements and properties in maps, so a repeated name silently replaces the
/// first and the body would be read with the wrong layout; count the header lines instead.
fn check_unique_names(header: &Header, header_text: &str) -> std::result::Result<(), String> {
    let declared = |word: &str| {
        header_text
            .lines()
            .filter(|l| l.split_ascii_whitespace().next() == Some(word))
            .count()
    };
    let properties: usize = header.elements.values().map(|e| e.properties.len()).sum();
    if declared("element") != header.elements.len() || declared("property") != properties {
        return Err("bad PLY header: an element or property name is declared twice".into());
    }
    Ok(())
}

fn one_line(message: &str) -> String {
    message.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// ply-rs's header error in words: its message ends with the Debug text of the grammar's
/// `ParseError { location: LineCol { line, column, offset }, expected: ... }`, which becomes the
/// column it names.
fn header_message(message: &str) -> String {
    let message = one_line(message);
    let Some(at) = message.find(" Error: ParseError") else {
        return message;
    };
    let column = message[at..]
        .split("column: ")
        .nth(1)
        .and_then(|rest| rest.split(|c: char| !c.is_ascii_digit()).next())
        .filter(|c| !c.is_empty());
    let head = message[..at].replace("Couldn't parse line. String:", "cannot parse");
    match column {
        Some(c) => format!("{} (at column {c})", head.trim_end()),
        None => head.trim_end().to_string(),
    }
}

/// PLY's canonical name of a property type.
fn type_name(ty: &PropertyType) -> String {
    match ty {
        PropertyType::Scalar(s) => scalar_name(s).to_string(),
        PropertyType::List(count, item) => {
            format!("list<{},{}>", scalar_name(count), scalar_name(item))
        }
    }
}

fn scalar_name(ty: &ScalarType) -> &'static str {
    match ty {
        ScalarType::Char => "char",
        ScalarType::UChar => "uchar",
        ScalarType::Short => "short",
        ScalarType::UShort => "ushort",
        ScalarType::Int => "int",
        ScalarType::UInt => "uint",
        ScalarType::Float => "float",
        ScalarType::Double => "double",
    }
}

fn scalar_size(ty: &ScalarType) -> u64 {
    match ty {
        ScalarType::Char | ScalarType::UChar => 1,
        ScalarType::Short | ScalarType::UShort => 2,
        ScalarType::Int | ScalarType::UInt | ScalarType::Float => 4,
        ScalarType::Double => 8,
    }
}

/// What a vertex property means to aegis, decided by its name alone.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Slot {
    /// x, y or z (axis 0..3).
    Coord(usize),
    /// A colour channel of one naming family (see [`COLOUR_FAMILIES`]).
    Colour { family: usize, channel: usize },
    /// One of the label names in [`LABEL_NAMES`].
    Label(usize),
}

/// Colour naming families, in order of preference when a file has more than one.
const COLOUR_FAMILIES: [[&str; 3]; 3] = [
    ["red", "green", "blue"],
    ["r", "g", "b"],
    ["diffuse_red", "diffuse_green", "diffuse_blue"],
];

/// Label names, in order of preference.
const LABEL_NAMES: [&str; 3] = ["class", "label", "semantic"];

fn slot(name: &str) -> Option<Slot> {
    if let Some(axis) = ["x", "y", "z"].iter().position(|&a| a == name) {
        return Some(Slot::Coord(axis));
    }
    for (family, names) in COLOUR_FAMILIES.iter().enumerate() {
        if let Some(channel) = names.iter().position(|&c| c == name) {
            return Some(Slot::Colour { family, channel });
        }
    }
    LABEL_NAMES.iter().position(|&l| l == name).map(Slot::Label)
}

/// Which colour family and label name of the vertex element aegis uses.
#[derive(Debug)]
struct VertexLayout {
    colour_family: Option<usize>,
    label: Option<usize>,
}

impl VertexLayout {
    /// Checks the vertex element's properties: x/y/z present and scalar, colour and label types.
    fn new(vertex: &ElementDef) -> std::result::Result<Self, String> {
        let scalar = |name: &str| match vertex.properties.get(name).map(|p| &p.data_type) {
            Some(PropertyType::Scalar(s)) => Ok(Some(s.clone())),
            Some(PropertyType::List(..)) => Err(format!(
                "vertex property {name} is a list; it must be a single number"
            )),
            None => Ok(None),
        };
        let mut missing = Vec::new();
        for axis in ["x", "y", "z"] {
            if scalar(axis)?.is_none() {
                missing.push(axis);
            }
        }
        if !missing.is_empty() {
            let have: Vec<&str> = vertex.properties.keys().map(String::as_str).collect();
            return Err(format!(
                "the vertex element has no {} coordinate (its properties: {})",
                missing.join(", "),
                have.join(", ")
            ));
        }
        // A family counts only when all three channels are there: a lone `r` may be a radius.
        let colour_family = COLOUR_FAMILIES
            .iter()
            .position(|names| names.iter().all(|n| vertex.properties.contains_key(*n)));
        if let Some(family) = colour_family {
            for name in COLOUR_FAMILIES[family] {
                if let Some(
                    other @ (ScalarType::Char
                    | ScalarType::Short
                    | ScalarType::Int
                    | ScalarType::UInt),
                ) = scalar(name)?
                {
                    return Err(format!(
                        "colour property {name} has type {}; aegis reads uchar, ushort, float or double",
                        scalar_name(&other)
                    ));
                }
            }
        }
        let label = LABEL_NAMES
            .iter()
            .position(|n| vertex.properties.contains_key(*n));
        if let Some(k) = label {
            let name = LABEL_NAMES[k];
            if let Some(ScalarType::Float | ScalarType::Double) = scalar(name)? {
                return Err(format!(
                    "label property {name} is a floating-point number; labels must be an integer type"
                ));
            }
        }
        Ok(VertexLayout {
            colour_family,
            label,
        })
    }
}

/// One parsed vertex: every slot of every naming family, so that parsing needs no layout.
#[derive(Clone, Copy, Debug, Default)]
struct Row {
    xyz: [f64; 3],
    colour: [[f32; 3]; COLOUR_FAMILIES.len()],
    label: [i64; LABEL_NAMES.len()],
}

impl Row {
    /// Stores `value` of property `name`; `colour_scale` maps the property's type to [0, 1].
    fn put(&mut self, name: &str, value: f64, colour_scale: f32) -> PropertyAccessResult {
        match slot(name) {
            Some(Slot::Coord(axis)) => self.xyz[axis] = value,
            Some(Slot::Colour { family, channel }) => {
                self.colour[family][channel] = value as f32 / colour_scale
            }
            // Integer types only (checked by the layout); f64 holds every 32-bit integer exactly.
            Some(Slot::Label(k)) => self.label[k] = value as i64,
            None => return PropertyAccessResult::Ignored,
        }
        PropertyAccessResult::Set
    }
}

/// The factor that maps a colour stored as `ty` to [0, 1].
fn colour_scale(ty: &ScalarType) -> f32 {
    match ty {
        ScalarType::UChar => 255.0,
        ScalarType::UShort => 65535.0,
        _ => 1.0,
    }
}

impl PropertyAccess for Row {
    fn new() -> Self {
        Row::default()
    }
    fn set_char(&mut self, name: &str, v: i8) -> PropertyAccessResult {
        self.put(name, v.into(), 1.0)
    }
    fn set_uchar(&mut self, name: &str, v: u8) -> PropertyAccessResult {
        self.put(name, v.into(), colour_scale(&ScalarType::UChar))
    }
    fn set_short(&mut self, name: &str, v: i16) -> PropertyAccessResult {
        self.put(name, v.into(), 1.0)
    }
    fn set_ushort(&mut self, name: &str, v: u16) -> PropertyAccessResult {
        self.put(name, v.into(), colour_scale(&ScalarType::UShort))
    }
    fn set_int(&mut self, name: &str, v: i32) -> PropertyAccessResult {
        self.put(name, v.into(), 1.0)
    }
    fn set_uint(&mut self, name: &str, v: u32) -> PropertyAccessResult {
        self.put(name, v.into(), 1.0)
    }
    fn set_float(&mut self, name: &str, v: f32) -> PropertyAccessResult {
        self.put(name, v.into(), 1.0)
    }
    fn set_double(&mut self, name: &str, v: f64) -> PropertyAccessResult {
        self.put(name, v, 1.0)
    }
}

/// The element type for everything that is not the vertex element: parsed, then dropped.
struct Ignore;

impl PropertyAccess for Ignore {
    fn new() -> Self {
        Ignore
    }
}

/// Reads a binary body with ply-rs-bw after checking its length against the header.
fn read_binary_body(body: &[u8], header: &Header) -> std::result::Result<Vec<Row>, String> {
    let least = min_binary_len(header).ok_or("the header's element counts are impossibly large")?;
    if (body.len() as u64) < least {
        return Err(format!(
            "truncated body: the header describes at least {least} bytes of data, the file has {}",
            body.len()
        ));
    }
    let mut reader = Reader::new(body);
    let mut rows = Vec::new();
    for element in header.elements.values() {
        let result = if element.name == "vertex" {
            Parser::<Row>::new()
                .read_payload_for_element(&mut reader, element, header)
                .map(|r| rows = r)
        } else {
            Parser::<Ignore>::new()
                .read_payload_for_element(&mut reader, element, header)
                .map(drop)
        };
        result.map_err(|e| match e.kind() {
            std::io::ErrorKind::UnexpectedEof => {
                format!("truncated body: {}", one_line(&e.to_string()))
            }
            _ => format!("bad binary body: {}", one_line(&e.to_string())),
        })?;
    }
    let extra = reader.into_inner().len();
    if extra > 0 {
        return Err(format!(
            "the body has {extra} bytes more than the header's element counts describe"
        ));
    }
    Ok(rows)
}

/// The smallest body the header allows (lists counted as empty); `None` on overflow.
fn min_binary_len(header: &Header) -> Option<u64> {
    header.elements.values().try_fold(0u64, |total, e| {
        let per_entry: u64 = e
            .properties
            .values()
            .map(|p| match &p.data_type {
                PropertyType::Scalar(s) => scalar_size(s),
                PropertyType::List(count, _) => scalar_size(count),
            })
            .sum();
        total.checked_add(per_entry.checked_mul(e.count as u64)?)
    })
}

/// Reads an ascii body: one entry per line, values separated by spaces.
fn read_ascii_body(
    body: &[u8],
    header: &Header,
    header_lines: usize,
) -> std::result::Result<Vec<Row>, String> {
    let text = std::str::from_utf8(body)
        .map_err(|e| format!("the ascii body is not text (byte {})", e.valid_up_to()))?;
    // Line numbers in messages count from the top of the file.
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + header_lines + 1, l))
        .filter(|(_, l)| !l.trim().is_empty());
    let mut rows = Vec::new();
    for element in header.elements.values() {
        let is_vertex = element.name == "vertex";
        for done in 0..element.count {
            let Some((number, line)) = lines.next() else {
                return Err(format!(
                    "truncated body: element {} has {done} of the {} lines the header declares",
                    element.name, element.count
                ));
            };
            let row = parse_ascii_line(line, element)
                .map_err(|problem| format!("line {number}: {problem}"))?;
            if is_vertex {
                rows.push(row);
            }
        }
    }
    if let Some((number, _)) = lines.next() {
        return Err(format!(
            "line {number}: more data than the header's element counts describe"
        ));
    }
    Ok(rows)
}

/// Parses one ascii entry of `element`; every value is checked, not only the ones aegis keeps.
fn parse_ascii_line(line: &str, element: &ElementDef) -> std::result::Result<Row, String> {
    let mut tokens = line.split_ascii_whitespace();
    let mut row = Row::default();
    for p in element.properties.values() {
        match &p.data_type {
            PropertyType::Scalar(ty) => {
                let token = tokens.next();
                let value = ascii_value(token, ty, &p.name)?;
                // Below 2^14 float32's half spacing is under 1 mm: only larger values need
                // the text read again.
                if let (ScalarType::Float, true, Some(Slot::Coord(_)), Some(text)) =
                    (ty, value.abs() >= 16384.0, slot(&p.name), token)
                {
                    // The text may hold more than float32 does (a georeferenced scan written
                    // as "float"): the same check as for double coordinates.
                    let exact: f64 = text.parse().unwrap_or(value);
                    if value.is_finite() && (exact - value).abs() > COORDINATE_TOLERANCE {
                        return Err(format!(
                            "property {}: {text} is declared float, which holds it only as \
                             {}: coordinates this far from the origin lose more than {} mm; \
                             move the cloud near the origin first (subtract its centre)",
                            p.name,
                            value as f32,
                            COORDINATE_TOLERANCE * 1e3
                        ));
                    }
                }
                row.put(&p.name, value, colour_scale(ty));
            }
            PropertyType::List(count_ty, item_ty) => {
                let count = ascii_value(tokens.next(), count_ty, &p.name)?;
                if count < 0.0 {
                    return Err(format!("list {} has a negative length", p.name));
                }
                for _ in 0..count as u64 {
                    ascii_value(tokens.next(), item_ty, &p.name)?;
                }
            }
        }
    }
    let extra = tokens.count();
    if extra > 0 {
        return Err(format!(
            "{extra} more values than the {} element's properties describe",
            element.name
        ));
    }
    Ok(row)
}

/// Parses one ascii value of type `ty`, exactly as the binary reader would have decoded it.
fn ascii_value(
    token: Option<&str>,
    ty: &ScalarType,
    name: &str,
) -> std::result::Result<f64, String> {
    let token = token.ok_or_else(|| format!("the line ends before property {name}"))?;
    let bad = || format!("property {name}: {token:?} is not a {}", scalar_name(ty));
    let (lo, hi) = match ty {
        // Parse as f32 directly: going through f64 could round differently from the binary path.
        ScalarType::Float => return token.parse::<f32>().map(f64::from).map_err(|_| bad()),
        ScalarType::Double => return token.parse::<f64>().map_err(|_| bad()),
        ScalarType::Char => (i8::MIN.into(), i8::MAX.into()),
        ScalarType::UChar => (0, u8::MAX.into()),
        ScalarType::Short => (i16::MIN.into(), i16::MAX.into()),
        ScalarType::UShort => (0, u16::MAX.into()),
        ScalarType::Int => (i32::MIN.into(), i32::MAX.into()),
        ScalarType::UInt => (0, u32::MAX.into()),
    };
    let v: i64 = token.parse().map_err(|_| bad())?;
    if !(lo..=hi).contains(&v) {
        return Err(format!(
            "property {name}: {v} is out of range for {}",
            scalar_name(ty)
        ));
    }
    Ok(v as f64)
}

/// How far, in metres, reading a coordinate into float32 may move it.
const COORDINATE_TOLERANCE: f64 = 1e-3;

/// Turns parsed rows into a [`Cloud`], checking coordinates, colours and labels.
fn rows_to_cloud(
    rows: &[Row],
    layout: &VertexLayout,
    opts: &ReadOptions,
) -> std::result::Result<(Cloud, usize), String> {
    let points: Vec<[f32; 3]> = rows.iter().map(|r| r.xyz.map(|c| c as f32)).collect();
    // Doubles far from the origin (georeferenced scans) would be moved silently by the cast.
    let moved = |c: f64| {
        let f = c as f32;
        f.is_finite() && (c - f64::from(f)).abs() > COORDINATE_TOLERANCE
    };
    if let Some((i, r)) = rows
        .iter()
        .enumerate()
        .find(|(_, r)| r.xyz.iter().any(|&c| moved(c)))
    {
        let c = r.xyz.into_iter().find(|&c| moved(c)).expect("found");
        return Err(format!(
            "point {i} has coordinate {c}, which float32 (what aegis computes in) holds only as \
             {}: coordinates this far from the origin lose more than {} mm; move the cloud near \
             the origin first (subtract its centre)",
            c as f32,
            COORDINATE_TOLERANCE * 1e3
        ));
    }
    let colors = layout
        .colour_family
        .map(|family| colours_of(rows, family))
        .transpose()?;
    let labels = layout.label.map(|k| labels_of(rows, k)).transpose()?;
    let cloud = Cloud {
        points,
        colors,
        labels,
    };
    // Checked in f32: a double such as 1e300 becomes infinite here and is just as unusable.
    let valid: Vec<usize> = (0..cloud.len())
        .filter(|&i| cloud.points[i].iter().all(|c| c.is_finite()))
        .collect();
    let invalid = cloud.len() - valid.len();
    if invalid == 0 {
        return Ok((cloud, 0));
    }
    if !opts.drop_invalid {
        let noun = if invalid == 1 {
            "point has"
        } else {
            "points have"
        };
        return Err(format!(
            "{invalid} {noun} NaN or infinite coordinates; drop them first: `aegis subsample \
             IN.ply OUT.ply --drop-invalid` writes the cloud without them, grid-subsampled at \
             0.04 m as ScanNetPR's clouds are (`extract`, `pyramid` and `info` take \
             --drop-invalid too)"
        ));
    }
    if valid.is_empty() {
        return Err(format!(
            "no points left after dropping all {invalid} with NaN or infinite coordinates"
        ));
    }
    Ok((cloud.select(&valid), invalid))
}

fn colours_of(rows: &[Row], family: usize) -> std::result::Result<Vec<[f32; 3]>, String> {
    let colours: Vec<[f32; 3]> = rows.iter().map(|r| r.colour[family]).collect();
    let bad = colours
        .iter()
        .position(|c| c.iter().any(|v| !(0.0..=1.0).contains(v)));
    if let Some(i) = bad {
        return Err(format!(
            "point {i} has colour {:?}, outside [0, 1]: floating-point colours must be in [0, 1] (write 0-255 colours as uchar)",
            colours[i]
        ));
    }
    Ok(colours)
}

fn labels_of(rows: &[Row], k: usize) -> std::result::Result<Vec<i32>, String> {
    rows.iter()
        .enumerate()
        .map(|(i, r)| {
            i32::try_from(r.label[k]).map_err(|_| {
                format!(
                    "point {i} has {} {}, which does not fit in a 32-bit signed integer",
                    LABEL_NAMES[k], r.label[k]
                )
            })
        })
        .collect()
}

/// Writes `cloud` to `path` as binary little-endian PLY in the ScanNetPR layout.
///
/// Properties: `x y z` float, then `red green blue` uchar when the cloud has colours, then
/// `class` int when it has labels (absent ones are left out rather than written as zeros, so
/// that reading the file back gives the same cloud). The file is written to a temporary file
/// in the same folder and renamed into place, so a reader never sees half a file.
pub fn write_ply(path: &Path, cloud: &Cloud) -> Result<()> {
    check_lengths(cloud)?;
    // Dropped uncommitted (a failed write), the temporary file is removed.
    let staged = crate::data::atomic::Staged::new(path);
    write_to(staged.tmp(), path, cloud)?;
    staged.commit()
}

fn check_lengths(cloud: &Cloud) -> Result<()> {
    let n = cloud.len();
    let ragged = |what: &str, len: Option<usize>| match len {
        Some(len) if len != n => Err(Error::Invalid(format!(
            "cannot write a PLY file: the cloud has {n} points but {len} {what}"
        ))),
        _ => Ok(()),
    };
    ragged("colours", cloud.colors.as_ref().map(Vec::len))?;
    ragged("labels", cloud.labels.as_ref().map(Vec::len))
}

/// Writes `cloud` to `tmp`; errors name `dest`, the file the user asked for.
fn write_to(tmp: &Path, dest: &Path, cloud: &Cloud) -> Result<()> {
    let io = |e| Error::io(dest, e);
    let file = std::fs::File::create(tmp).map_err(io)?;
    let mut out = BufWriter::new(file);
    out.write_all(ply_header(cloud).as_bytes()).map_err(io)?;
    for i in 0..cloud.len() {
        for c in cloud.points[i] {
            out.write_all(&c.to_le_bytes()).map_err(io)?;
        }
        if let Some(colours) = &cloud.colors {
            out.write_all(&colours[i].map(colour_byte)).map_err(io)?;
        }
        if let Some(labels) = &cloud.labels {
            out.write_all(&labels[i].to_le_bytes()).map_err(io)?;
        }
    }
    let file = out.into_inner().map_err(|e| io(e.into_error()))?;
    // Flush to disk before the rename, or a crash could leave an empty file under the real name.
    file.sync_all().map_err(io)
}

fn ply_header(cloud: &Cloud) -> String {
    let mut h = format!(
        "ply\nformat binary_little_endian 1.0\ncomment written by aegis\nelement vertex {}\n\
         property float x\nproperty float y\nproperty float z\n",
        cloud.len()
    );
    if cloud.colors.is_some() {
        h.push_str("property uchar red\nproperty uchar green\nproperty uchar blue\n");
    }
    if cloud.labels.is_some() {
        h.push_str("property int class\n");
    }
    h.push_str("end_header\n");
    h
}

/// A colour in [0, 1] as a byte; out-of-range values saturate and NaN becomes 0.
fn colour_byte(c: f32) -> u8 {
    (c * 255.0).round().clamp(0.0, 255.0) as u8
}
