//! Stanford PLY, ASCII and binary (little- and big-endian reading, little-endian writing).

use std::fmt::Write as _;
use std::path::Path;

use glam::DVec3;

use super::{read_file, v_down_to_up, v_up_to_down, write_atomic};
use crate::{MeshError, Result, TriMesh};

/// How [`ply_to_bytes`] encodes the element data.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum PlyFormat {
    /// `format ascii 1.0`: one element per line, numbers as shortest round-trip decimals.
    Ascii,
    /// `format binary_little_endian 1.0`: compact and exact.
    #[default]
    BinaryLittleEndian,
}

/// The PLY file of `mesh`.
///
/// Header: `element vertex N` with `double x y z`, then `uchar red green blue` when the mesh has colours
/// (each channel `round(255 * clamp(c, 0, 1))`) and `double s t` when it has texture coordinates
/// (t = 1 - v, see [`crate::io`]); `element face F` with `property list uchar int vertex_indices`
/// (`uint` if an index exceeds `i32::MAX`).
pub fn ply_to_bytes(mesh: &TriMesh, format: PlyFormat) -> Result<Vec<u8>> {
    mesh.validate()?;
    let wide_index = mesh.vertices.len() > i32::MAX as usize;
    let mut header = String::new();
    let fmt = match format {
        PlyFormat::Ascii => "ascii",
        PlyFormat::BinaryLittleEndian => "binary_little_endian",
    };
    let _ = write!(
        header,
        "ply\nformat {fmt} 1.0\ncomment TerraMesh mesh\nelement vertex {}\n\
         property double x\nproperty double y\nproperty double z\n",
        mesh.vertices.len()
    );
    if mesh.colors.is_some() {
        header.push_str("property uchar red\nproperty uchar green\nproperty uchar blue\n");
    }
    if mesh.uvs.is_some() {
        header.push_str("property double s\nproperty double t\n");
    }
    let index_type = if wide_index { "uint" } else { "int" };
    let _ = write!(
        header,
        "element face {}\nproperty list uchar {index_type} vertex_indices\nend_header\n",
        mesh.faces.len()
    );
    let colors = mesh.colors.as_deref();
    let uvs = mesh.uvs.as_deref();
    let quantise = |c: f32| (c.clamp(0.0, 1.0) * 255.0).round() as u8;
    match format {
        PlyFormat::Ascii => {
            let mut s = header;
            s.reserve(48 * mesh.vertices.len() + 24 * mesh.faces.len());
            for (i, v) in mesh.vertices.iter().enumerate() {
                let _ = write!(s, "{} {} {}", v.x, v.y, v.z);
                if let Some(c) = colors {
                    let [r, g, b] = c[i].map(quantise);
                    let _ = write!(s, " {r} {g} {b}");
                }
                if let Some(t) = uvs {
                    let _ = write!(s, " {} {}", f64::from(t[i][0]), v_down_to_up(t[i][1]));
                }
                s.push('\n');
            }
            for [a, b, c] in &mesh.faces {
                let _ = writeln!(s, "3 {a} {b} {c}");
            }
            Ok(s.into_bytes())
        }
        PlyFormat::BinaryLittleEndian => {
            let per_vertex = 24 + if colors.is_some() { 3 } else { 0 } + if uvs.is_some() { 16 } else { 0 };
            let mut out = header.into_bytes();
            out.reserve(per_vertex * mesh.vertices.len() + 13 * mesh.faces.len());
            for (i, v) in mesh.vertices.iter().enumerate() {
                for x in v.to_array() {
                    out.extend_from_slice(&x.to_le_bytes());
                }
                if let Some(c) = colors {
                    out.extend(c[i].map(quantise));
                }
                if let Some(t) = uvs {
                    out.extend_from_slice(&f64::from(t[i][0]).to_le_bytes());
                    out.extend_from_slice(&v_down_to_up(t[i][1]).to_le_bytes());
                }
            }
            for f in &mesh.faces {
                out.push(3);
                for i in f {
                    out.extend_from_slice(&i.to_le_bytes());
                }
            }
            Ok(out)
        }
    }
}

/// Writes `mesh` as PLY (atomically).
pub fn write_ply(path: &Path, mesh: &TriMesh, format: PlyFormat) -> Result<()> {
    write_atomic(path, &ply_to_bytes(mesh, format)?)
}

/// Reads a PLY file.
pub fn read_ply(path: &Path) -> Result<TriMesh> {
    parse_ply(&read_file(path)?, path)
}

/// Parses a PLY file (ASCII, binary little- or big-endian); `path` is only used in error messages.
///
/// The `vertex` element needs `x y z` of any numeric type; `red green blue` are read as colours
/// (integers scaled by their type's maximum, floats as they are); `s t`, `u v`, `texture_u texture_v`
/// or `texture_s texture_t` as texture coordinates (v = 1 - t). The `face` element's
/// `vertex_indices` (or `vertex_index`) list is split into a triangle fan. Other properties and elements
/// are skipped. Errors in the header or an ASCII body are [`MeshError::Parse`] with the line, errors in
/// a binary body [`MeshError::Binary`] with the byte offset.
pub fn parse_ply(bytes: &[u8], path: &Path) -> Result<TriMesh> {
    let header = parse_header(bytes, path)?;
    let body = &bytes[header.body_start..];
    let mut reader: Box<dyn ValueReader + '_> = match header.encoding {
        Encoding::Ascii => {
            let text = std::str::from_utf8(body).map_err(|e| {
                let line = header.body_line + body[..e.valid_up_to()].iter().filter(|&&b| b == b'\n').count();
                MeshError::parse(path, line, "ASCII PLY body is not text")
            })?;
            Box::new(AsciiReader { path, text, pos: 0, line: header.body_line, token_line: header.body_line })
        }
        Encoding::BinaryLittle | Encoding::BinaryBig => Box::new(BinaryReader {
            path,
            data: body,
            pos: 0,
            base: header.body_start,
            big_endian: header.encoding == Encoding::BinaryBig,
        }),
    };

    let mut vertices: Vec<DVec3> = Vec::new();
    let mut colors: Option<Vec<[f32; 3]>> = None;
    let mut uvs: Option<Vec<[f32; 2]>> = None;
    let mut faces: Vec<[u32; 3]> = Vec::new();
    let mut seen_vertex = false;
    let mut n_vertices = 0usize;
    // Another element without properties takes no bytes whatever its count, so skipping it costs no time.
    let read = |e: &&Element| !e.props.is_empty() || e.name == "vertex" || e.name == "face";
    for element in header.elements.iter().filter(read) {
        // Never trust a header count for allocation: a corrupt one could ask for terabytes.
        let reserve = element.count.min(body.len());
        match element.name.as_str() {
            "vertex" if !seen_vertex => {
                seen_vertex = true;
                n_vertices = element.count;
                let layout = VertexLayout::new(element, path)?;
                vertices.reserve(reserve);
                if layout.color.is_some() {
                    colors = Some(Vec::with_capacity(reserve));
                }
                if layout.uv.is_some() {
                    uvs = Some(Vec::with_capacity(reserve));
                }
                let mut values = vec![0.0f64; element.props.len()];
                for index in 0..element.count {
                    for (slot, prop) in values.iter_mut().zip(&element.props) {
                        *slot = match prop.kind {
                            Kind::Scalar(s) => reader.scalar(s)?,
                            Kind::List { count, item } => {
                                let n = reader.count(count)?;
                                for _ in 0..n {
                                    reader.scalar(item)?;
                                }
                                0.0
                            }
                        };
                    }
                    let p = DVec3::new(values[layout.xyz[0]], values[layout.xyz[1]], values[layout.xyz[2]]);
                    if !p.is_finite() {
                        return Err(reader.error(format!("vertex {index} is not finite: {:?}", p.to_array())));
                    }
                    vertices.push(p);
                    if let (Some(c), Some((ids, scale))) = (colors.as_mut(), layout.color) {
                        let rgb = ids.map(|k| scale_color(values[k], scale));
                        // Float channels may hold NaN or infinities, which no writer can store.
                        if !rgb.iter().all(|x| x.is_finite()) {
                            return Err(reader.error(format!("the colour of vertex {index} is not finite: {rgb:?}")));
                        }
                        c.push(rgb);
                    }
                    if let (Some(t), Some([iu, iv])) = (uvs.as_mut(), layout.uv) {
                        let uv = [values[iu] as f32, v_up_to_down(values[iv])];
                        if !uv.iter().all(|x| x.is_finite()) {
                            return Err(reader.error(format!("the texture coordinate of vertex {index} is not finite: {uv:?}")));
                        }
                        t.push(uv);
                    }
                }
            }
            "face" => {
                let list = element
                    .props
                    .iter()
                    .position(|p| p.name == "vertex_indices" || p.name == "vertex_index")
                    .ok_or_else(|| MeshError::parse(path, element.line, "face element has no `vertex_indices` list"))?;
                if !matches!(element.props[list].kind, Kind::List { .. }) {
                    return Err(MeshError::parse(path, element.line, "`vertex_indices` must be a list property"));
                }
                if !seen_vertex {
                    return Err(MeshError::parse(path, element.line, "face element before the vertex element"));
                }
                faces.reserve(reserve);
                let mut polygon: Vec<u32> = Vec::new();
                for face in 0..element.count {
                    for (k, prop) in element.props.iter().enumerate() {
                        match prop.kind {
                            Kind::Scalar(s) => {
                                reader.scalar(s)?;
                            }
                            Kind::List { count, item } => {
                                let n = reader.count(count)?;
                                if k != list {
                                    for _ in 0..n {
                                        reader.scalar(item)?;
                                    }
                                    continue;
                                }
                                if n < 3 {
                                    return Err(
                                        reader.error(format!("face {face} has {n} vertices, at least 3 needed"))
                                    );
                                }
                                polygon.clear();
                                for _ in 0..n {
                                    let x = reader.scalar(item)?;
                                    if !(x >= 0.0 && x.fract() == 0.0 && x < n_vertices as f64) {
                                        return Err(reader.error(format!(
                                            "face {face} refers to vertex {x}, but the file has {n_vertices} vertices"
                                        )));
                                    }
                                    polygon.push(x as u32);
                                }
                                for j in 1..polygon.len() - 1 {
                                    faces.push([polygon[0], polygon[j], polygon[j + 1]]);
                                }
                            }
                        }
                    }
                }
            }
            _ => {
                for _ in 0..element.count {
                    for prop in &element.props {
                        match prop.kind {
                            Kind::Scalar(s) => {
                                reader.scalar(s)?;
                            }
                            Kind::List { count, item } => {
                                let n = reader.count(count)?;
                                for _ in 0..n {
                                    reader.scalar(item)?;
                                }
                            }
                        }
                    }
                }
            }
        }
    }
    if !seen_vertex {
        return Err(MeshError::parse(path, header.body_line.saturating_sub(1), "no `vertex` element in the header"));
    }
    let mesh = TriMesh { vertices, faces, colors, uvs };
    mesh.validate()?;
    Ok(mesh)
}

fn scale_color(x: f64, scale: Option<f64>) -> f32 {
    match scale {
        // Divide in f32 so that k / 255 matches what callers compute for 8-bit colours.
        Some(max) => x as f32 / max as f32,
        None => x as f32,
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Encoding {
    Ascii,
    BinaryLittle,
    BinaryBig,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn from_name(name: &str) -> Option<Self> {
        Some(match name {
            "char" | "int8" => Self::I8,
            "uchar" | "uint8" => Self::U8,
            "short" | "int16" => Self::I16,
            "ushort" | "uint16" => Self::U16,
            "int" | "int32" => Self::I32,
            "uint" | "uint32" => Self::U32,
            "float" | "float32" => Self::F32,
            "double" | "float64" => Self::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            Self::I8 | Self::U8 => 1,
            Self::I16 | Self::U16 => 2,
            Self::I32 | Self::U32 | Self::F32 => 4,
            Self::F64 => 8,
        }
    }
    fn is_integer(self) -> bool {
        !matches!(self, Self::F32 | Self::F64)
    }
    /// The value that means full intensity for a colour channel of this type (`None` for floats).
    fn color_max(self) -> Option<f64> {
        match self {
            Self::U8 | Self::I8 => Some(255.0),
            Self::U16 | Self::I16 => Some(65535.0),
            Self::U32 | Self::I32 => Some(u32::MAX as f64),
            Self::F32 | Self::F64 => None,
        }
    }
}

#[derive(Clone, Copy, Debug)]
enum Kind {
    Scalar(Scalar),
    List { count: Scalar, item: Scalar },
}

#[derive(Debug)]
struct Property {
    name: String,
    kind: Kind,
}

#[derive(Debug)]
struct Element {
    name: String,
    count: usize,
    props: Vec<Property>,
    line: usize,
}

struct Header {
    encoding: Encoding,
    elements: Vec<Element>,
    body_start: usize,
    /// Line number of the first body line (for ASCII error messages).
    body_line: usize,
}

fn parse_header(bytes: &[u8], path: &Path) -> Result<Header> {
    let mut pos = 0usize;
    let mut line_no = 0usize;
    let mut encoding = None;
    let mut elements: Vec<Element> = Vec::new();
    loop {
        if pos >= bytes.len() {
            return Err(MeshError::parse(path, line_no, "header ends without `end_header`"));
        }
        let end = bytes[pos..].iter().position(|&b| b == b'\n').map_or(bytes.len(), |k| pos + k);
        let raw = &bytes[pos..end];
        pos = (end + 1).min(bytes.len());
        line_no += 1;
        let line = std::str::from_utf8(raw)
            .map_err(|_| MeshError::parse(path, line_no, "header line is not text"))?
            .trim_end_matches('\r')
            .trim();
        if line_no == 1 {
            if line != "ply" {
                return Err(MeshError::parse(path, 1, format!("a PLY file starts with `ply`, found `{line}`")));
            }
            continue;
        }
        let mut tok = line.split_whitespace();
        match tok.next() {
            None | Some("comment") | Some("obj_info") => {}
            Some("format") => {
                let kind = tok.next().unwrap_or("");
                encoding = Some(match kind {
                    "ascii" => Encoding::Ascii,
                    "binary_little_endian" => Encoding::BinaryLittle,
                    "binary_big_endian" => Encoding::BinaryBig,
                    _ => return Err(MeshError::parse(path, line_no, format!("unknown PLY format `{kind}`"))),
                });
                if tok.next() != Some("1.0") {
                    return Err(MeshError::parse(path, line_no, "only PLY version 1.0 is read"));
                }
            }
            Some("element") => {
                let (Some(name), Some(count), None) = (tok.next(), tok.next(), tok.next()) else {
                    return Err(MeshError::parse(path, line_no, "expected `element <name> <count>`"));
                };
                let count = count.parse::<usize>().map_err(|_| {
                    MeshError::parse(path, line_no, format!("element count `{count}` is not a whole number"))
                })?;
                elements.push(Element { name: name.to_string(), count, props: Vec::new(), line: line_no });
            }
            Some("property") => {
                let words: Vec<&str> = tok.collect();
                let bad_type = |t: &str| MeshError::parse(path, line_no, format!("unknown property type `{t}`"));
                let prop = match words.as_slice() {
                    ["list", count, item, name] => {
                        let count = Scalar::from_name(count).ok_or_else(|| bad_type(count))?;
                        let item = Scalar::from_name(item).ok_or_else(|| bad_type(item))?;
                        if !count.is_integer() {
                            return Err(MeshError::parse(path, line_no, "a list count must have an integer type"));
                        }
                        Property { name: name.to_string(), kind: Kind::List { count, item } }
                    }
                    [ty, name] => Property {
                        name: name.to_string(),
                        kind: Kind::Scalar(Scalar::from_name(ty).ok_or_else(|| bad_type(ty))?),
                    },
                    _ => {
                        return Err(MeshError::parse(
                            path,
                            line_no,
                            "expected `property <type> <name>` or `property list <type> <type> <name>`",
                        ));
                    }
                };
                let element = elements
                    .last_mut()
                    .ok_or_else(|| MeshError::parse(path, line_no, "property before any element"))?;
                element.props.push(prop);
            }
            Some("end_header") => break,
            Some(other) => {
                return Err(MeshError::parse(path, line_no, format!("unknown header keyword `{other}`")));
            }
        }
    }
    let encoding = encoding.ok_or_else(|| MeshError::parse(path, line_no, "header has no `format` line"))?;
    Ok(Header { encoding, elements, body_start: pos, body_line: line_no + 1 })
}

/// Where the vertex element keeps the properties a mesh needs.
struct VertexLayout {
    xyz: [usize; 3],
    /// Indices of red, green, blue and the integer full scale (None for float channels).
    color: Option<([usize; 3], Option<f64>)>,
    uv: Option<[usize; 2]>,
}

impl VertexLayout {
    fn new(element: &Element, path: &Path) -> Result<Self> {
        let find = |name: &str| element.props.iter().position(|p| p.name == name && matches!(p.kind, Kind::Scalar(_)));
        let need = |name: &str| {
            find(name)
                .ok_or_else(|| MeshError::parse(path, element.line, format!("vertex element has no scalar `{name}`")))
        };
        let xyz = [need("x")?, need("y")?, need("z")?];
        let color = match (find("red"), find("green"), find("blue")) {
            (Some(r), Some(g), Some(b)) => {
                let Kind::Scalar(s) = element.props[r].kind else { unreachable!("find keeps scalars only") };
                Some(([r, g, b], s.color_max()))
            }
            _ => None,
        };
        let uv = [("s", "t"), ("u", "v"), ("texture_u", "texture_v"), ("texture_s", "texture_t")]
            .iter()
            .find_map(|(a, b)| Some([find(a)?, find(b)?]));
        Ok(Self { xyz, color, uv })
    }
}

/// Reads the numbers of a PLY body one at a time, whatever its encoding.
trait ValueReader {
    /// The next value of type `s`, as f64 (exact for every PLY type).
    fn scalar(&mut self, s: Scalar) -> Result<f64>;
    /// An error at the current position.
    fn error(&self, message: String) -> MeshError;
    /// The next list length.
    fn count(&mut self, s: Scalar) -> Result<usize> {
        let x = self.scalar(s)?;
        if !(x >= 0.0 && x.fract() == 0.0) {
            return Err(self.error(format!("list length {x} is not a non-negative whole number")));
        }
        Ok(x as usize)
    }
}

struct AsciiReader<'a> {
    path: &'a Path,
    text: &'a str,
    pos: usize,
    /// Line of `pos`.
    line: usize,
    /// Line of the last token read.
    token_line: usize,
}

impl ValueReader for AsciiReader<'_> {
    fn scalar(&mut self, s: Scalar) -> Result<f64> {
        let bytes = self.text.as_bytes();
        while self.pos < bytes.len() && bytes[self.pos].is_ascii_whitespace() {
            if bytes[self.pos] == b'\n' {
                self.line += 1;
            }
            self.pos += 1;
        }
        self.token_line = self.line;
        if self.pos >= bytes.len() {
            return Err(MeshError::parse(self.path, self.line, "file ends before all elements are read"));
        }
        let start = self.pos;
        while self.pos < bytes.len() && !bytes[self.pos].is_ascii_whitespace() {
            self.pos += 1;
        }
        let tok = &self.text[start..self.pos];
        let x: f64 = tok.parse().map_err(|_| self.error(format!("`{tok}` is not a number")))?;
        if s.is_integer() && x.fract() != 0.0 {
            return Err(self.error(format!("`{tok}` is not an integer")));
        }
        Ok(x)
    }
    fn error(&self, message: String) -> MeshError {
        MeshError::parse(self.path, self.token_line, message)
    }
}

struct BinaryReader<'a> {
    path: &'a Path,
    data: &'a [u8],
    pos: usize,
    /// Offset of the body in the file, for error messages.
    base: usize,
    big_endian: bool,
}

impl ValueReader for BinaryReader<'_> {
    fn scalar(&mut self, s: Scalar) -> Result<f64> {
        let n = s.size();
        let Some(b) = self.data.get(self.pos..self.pos + n) else {
            return Err(self.error("file ends before all elements are read".to_string()));
        };
        self.pos += n;
        let mut buf = [0u8; 8];
        buf[..n].copy_from_slice(b);
        if self.big_endian {
            buf[..n].reverse();
        }
        let [b0, b1, b2, b3, ..] = buf;
        Ok(match s {
            Scalar::I8 => f64::from(b0 as i8),
            Scalar::U8 => f64::from(b0),
            Scalar::I16 => f64::from(i16::from_le_bytes([b0, b1])),
            Scalar::U16 => f64::from(u16::from_le_bytes([b0, b1])),
            Scalar::I32 => f64::from(i32::from_le_bytes([b0, b1, b2, b3])),
            Scalar::U32 => f64::from(u32::from_le_bytes([b0, b1, b2, b3])),
            Scalar::F32 => f64::from(f32::from_le_bytes([b0, b1, b2, b3])),
            Scalar::F64 => f64::from_le_bytes(buf),
        })
    }
    fn error(&self, message: String) -> MeshError {
        MeshError::binary(self.path, self.base + self.pos, message)
    }
}
