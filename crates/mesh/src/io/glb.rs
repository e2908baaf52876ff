//! Binary glTF 2.0 (`.glb`): one mesh, one node, optional embedded PNG texture.

use std::path::Path;

use glam::DVec3;
use serde_json::{Map, Value, json};

use super::{RgbTexture, read_file, write_atomic};
use crate::{MeshError, Result, TriMesh};

const GLB_MAGIC: &[u8; 4] = b"glTF";
const CHUNK_JSON: u32 = 0x4E4F_534A;
const CHUNK_BIN: u32 = 0x004E_4942;
const ARRAY_BUFFER: u32 = 34962;
const ELEMENT_ARRAY_BUFFER: u32 = 34963;
const FLOAT: u32 = 5126;
const UNSIGNED_INT: u32 = 5125;
const LINEAR: u32 = 9729;
const CLAMP_TO_EDGE: u32 = 33071;
const MODE_POINTS: u32 = 0;
const MODE_TRIANGLES: u32 = 4;

/// How the scene node places our coordinates in glTF's y-up, right-handed frame.
///
/// The vertex data are always written unchanged (so [`parse_glb`] returns them exactly, in our frame);
/// only the node's `matrix` differs, and viewers apply it when they display the mesh.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum GlbFrame {
    /// No node transform: viewers take our x, y, z as glTF's (y up).
    #[default]
    AsIs,
    /// Our data are z-up (a world frame such as the dataset's): the node maps (x, y, z) to (x, z, -y).
    ZUp,
    /// Our data are in a camera frame (x right, y down, z forward): the node maps (x, y, z) to
    /// (x, -y, -z), so a viewer looking down glTF's -z sees what the camera saw, upright.
    Camera,
}

impl GlbFrame {
    /// Column-major node matrix; entries are exactly 0 and ±1.
    fn matrix(self) -> Option<[f32; 16]> {
        match self {
            Self::AsIs => None,
            Self::ZUp => Some([1., 0., 0., 0., 0., 0., -1., 0., 0., 1., 0., 0., 0., 0., 0., 1.]),
            Self::Camera => Some([1., 0., 0., 0., 0., -1., 0., 0., 0., 0., -1., 0., 0., 0., 0., 1.]),
        }
    }
}

/// What [`glb_to_bytes`] writes besides positions and faces.
#[derive(Clone, Copy, Debug)]
pub struct GlbOptions<'a> {
    /// An RGB texture to embed as PNG and map with the mesh's texture coordinates (required then).
    pub texture: Option<&'a RgbTexture>,
    /// Write area-weighted vertex normals (`NORMAL`); vertices in no non-degenerate face get +z.
    pub normals: bool,
    /// The node transform that orients the mesh for viewers.
    pub frame: GlbFrame,
}

impl Default for GlbOptions<'_> {
    fn default() -> Self {
        Self { texture: None, normals: true, frame: GlbFrame::AsIs }
    }
}

/// A mesh read from a `.glb` file, with its base-colour texture if it had a PNG one.
#[derive(Clone, Debug, PartialEq)]
pub struct GlbContents {
    /// Vertices (mesh-local coordinates, node transforms not applied), faces, colours and UVs.
    pub mesh: TriMesh,
    /// The base-colour texture of the first primitive that has one.
    pub texture: Option<RgbTexture>,
}

/// The `.glb` file of `mesh`.
///
/// Layout: one buffer (the BIN chunk) holding, each at a 4-byte-aligned offset, the `u32` indices,
/// `f32` positions (accessor `min` / `max` as the spec requires), optional normals, `f32` RGB
/// `COLOR_0`, `f32` `TEXCOORD_0` (v down, as in glTF) and the PNG image; a material with metallic 0,
/// roughness 1, double-sided, and the texture as `baseColorTexture` (linear filtering, clamp to edge).
/// When there are vertex colours and a texture, glTF viewers multiply them. A mesh without faces is
/// written as a `POINTS` primitive, an empty mesh as a file with no scene.
pub fn glb_to_bytes(mesh: &TriMesh, options: &GlbOptions<'_>) -> Result<Vec<u8>> {
    mesh.validate()?;
    if let Some(t) = options.texture {
        t.validate()?;
        if mesh.uvs.is_none() {
            return Err(MeshError::TextureWithoutUvs);
        }
    }
    let positions: Vec<[f32; 3]> = mesh.vertices.iter().map(|v| v.as_vec3().to_array()).collect();
    if let Some(index) = positions.iter().position(|p| !p.iter().all(|x| x.is_finite())) {
        return Err(MeshError::F32Overflow { index, value: mesh.vertices[index].to_array() });
    }

    let mut bin: Vec<u8> = Vec::new();
    let mut views: Vec<Value> = Vec::new();
    let mut accessors: Vec<Value> = Vec::new();
    let mut push_view = |bin: &mut Vec<u8>, bytes: &[u8], target: Option<u32>| -> usize {
        pad_to_4(bin, 0);
        let mut view = Map::new();
        view.insert("buffer".into(), json!(0));
        view.insert("byteOffset".into(), json!(bin.len()));
        view.insert("byteLength".into(), json!(bytes.len()));
        if let Some(t) = target {
            view.insert("target".into(), json!(t));
        }
        bin.extend_from_slice(bytes);
        views.push(Value::Object(view));
        views.len() - 1
    };
    let mut push_accessor = |view: usize, component: u32, count: usize, ty: &str, bounds: Option<(Value, Value)>| {
        let mut a = Map::new();
        a.insert("bufferView".into(), json!(view));
        a.insert("componentType".into(), json!(component));
        a.insert("count".into(), json!(count));
        a.insert("type".into(), json!(ty));
        if let Some((min, max)) = bounds {
            a.insert("min".into(), min);
            a.insert("max".into(), max);
        }
        accessors.push(Value::Object(a));
        accessors.len() - 1
    };

    let mut root = Map::new();
    root.insert("asset".into(), json!({ "version": "2.0", "generator": "TerraMesh (terramesh-mesh)" }));
    if mesh.vertices.is_empty() {
        // Only `asset` is required; a scene would need at least one node.
        return assemble(&Value::Object(root), &[]);
    }

    let n = mesh.vertices.len();
    let mut attributes = Map::new();
    let index_accessor = if mesh.faces.is_empty() {
        None
    } else {
        let bytes: Vec<u8> = mesh.faces.iter().flatten().flat_map(|i| i.to_le_bytes()).collect();
        let v = push_view(&mut bin, &bytes, Some(ELEMENT_ARRAY_BUFFER));
        Some(push_accessor(v, UNSIGNED_INT, 3 * mesh.faces.len(), "SCALAR", None))
    };

    let (lo, hi) = positions.iter().fold(([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]), |(mut lo, mut hi), p| {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
        (lo, hi)
    });
    let v = push_view(&mut bin, &f32_bytes(positions.iter().flatten()), Some(ARRAY_BUFFER));
    attributes.insert("POSITION".into(), json!(push_accessor(v, FLOAT, n, "VEC3", Some((json!(lo), json!(hi))))));

    if options.normals {
        let normals: Vec<[f32; 3]> = mesh
            .vertex_normals()
            .into_iter()
            .map(|v| if v == DVec3::ZERO { [0.0, 0.0, 1.0] } else { v.as_vec3().normalize().to_array() })
            .collect();
        let v = push_view(&mut bin, &f32_bytes(normals.iter().flatten()), Some(ARRAY_BUFFER));
        attributes.insert("NORMAL".into(), json!(push_accessor(v, FLOAT, n, "VEC3", None)));
    }
    if let Some(colors) = &mesh.colors {
        let v = push_view(&mut bin, &f32_bytes(colors.iter().flatten()), Some(ARRAY_BUFFER));
        attributes.insert("COLOR_0".into(), json!(push_accessor(v, FLOAT, n, "VEC3", None)));
    }
    if let Some(uvs) = &mesh.uvs {
        let v = push_view(&mut bin, &f32_bytes(uvs.iter().flatten()), Some(ARRAY_BUFFER));
        attributes.insert("TEXCOORD_0".into(), json!(push_accessor(v, FLOAT, n, "VEC2", None)));
    }

    let mut pbr = Map::new();
    pbr.insert("baseColorFactor".into(), json!([1.0, 1.0, 1.0, 1.0]));
    pbr.insert("metallicFactor".into(), json!(0.0));
    pbr.insert("roughnessFactor".into(), json!(1.0));
    if let Some(texture) = options.texture {
        let png = texture.to_png()?;
        let v = push_view(&mut bin, &png, None);
        root.insert("images".into(), json!([{ "bufferView": v, "mimeType": "image/png" }]));
        root.insert(
            "samplers".into(),
            json!([{ "magFilter": LINEAR, "minFilter": LINEAR, "wrapS": CLAMP_TO_EDGE, "wrapT": CLAMP_TO_EDGE }]),
        );
        root.insert("textures".into(), json!([{ "sampler": 0, "source": 0 }]));
        pbr.insert("baseColorTexture".into(), json!({ "index": 0, "texCoord": 0 }));
    }
    pad_to_4(&mut bin, 0);
    root.insert(
        "materials".into(),
        json!([{ "name": "terrain", "pbrMetallicRoughness": Value::Object(pbr), "doubleSided": true }]),
    );

    let mut primitive = Map::new();
    primitive.insert("attributes".into(), Value::Object(attributes));
    if let Some(i) = index_accessor {
        primitive.insert("indices".into(), json!(i));
    }
    primitive.insert("material".into(), json!(0));
    primitive.insert("mode".into(), json!(if mesh.faces.is_empty() { MODE_POINTS } else { MODE_TRIANGLES }));
    root.insert("meshes".into(), json!([{ "name": "terrain", "primitives": [Value::Object(primitive)] }]));

    let mut node = Map::new();
    node.insert("mesh".into(), json!(0));
    if let Some(m) = options.frame.matrix() {
        node.insert("matrix".into(), json!(m));
    }
    root.insert("nodes".into(), json!([Value::Object(node)]));
    root.insert("scenes".into(), json!([{ "nodes": [0] }]));
    root.insert("scene".into(), json!(0));
    root.insert("accessors".into(), Value::Array(accessors));
    root.insert("bufferViews".into(), Value::Array(views));
    root.insert("buffers".into(), json!([{ "byteLength": bin.len() }]));
    assemble(&Value::Object(root), &bin)
}

/// The 12-byte header, the JSON chunk (space-padded) and, if `bin` is not empty, the BIN chunk.
fn assemble(json: &Value, bin: &[u8]) -> Result<Vec<u8>> {
    let mut json_bytes = serde_json::to_vec(json).expect("a JSON value with string keys always serialises");
    pad_to_4(&mut json_bytes, b' ');
    debug_assert!(bin.len().is_multiple_of(4), "BIN chunk is padded by the caller");
    let total = 12 + 8 + json_bytes.len() as u64 + if bin.is_empty() { 0 } else { 8 + bin.len() as u64 };
    if total > u32::MAX as u64 {
        return Err(MeshError::TooLarge { what: "the .glb file", bytes: total, limit: u32::MAX as u64 });
    }
    let mut out = Vec::with_capacity(total as usize);
    out.extend_from_slice(GLB_MAGIC);
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(json_bytes.len() as u32).to_le_bytes());
    out.extend_from_slice(&CHUNK_JSON.to_le_bytes());
    out.extend_from_slice(&json_bytes);
    if !bin.is_empty() {
        out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
        out.extend_from_slice(&CHUNK_BIN.to_le_bytes());
        out.extend_from_slice(bin);
    }
    Ok(out)
}

fn pad_to_4(bytes: &mut Vec<u8>, fill: u8) {
    while !bytes.len().is_multiple_of(4) {
        bytes.push(fill);
    }
}

fn f32_bytes<'a>(values: impl Iterator<Item = &'a f32>) -> Vec<u8> {
    values.flat_map(|x| x.to_le_bytes()).collect()
}

/// Writes `mesh` as `.glb` (atomically).
pub fn write_glb(path: &Path, mesh: &TriMesh, options: &GlbOptions<'_>) -> Result<()> {
    write_atomic(path, &glb_to_bytes(mesh, options)?)
}

/// Reads a `.glb` file with its texture.
pub fn read_glb(path: &Path) -> Result<GlbContents> {
    parse_glb(&read_file(path)?, path)
}

/// Parses a `.glb` file (validated by the `gltf` crate); `path` is only used in error messages.
///
/// Every primitive of every mesh is read in mesh-local coordinates (node transforms, such as the one
/// [`GlbFrame`] writes, are not applied) and merged in file order. `TRIANGLES` and `POINTS` primitives
/// are read, indexed or not; positions must be f32; colours and texture coordinates of any glTF type
/// are converted to f32 (colours kept only if every primitive has them). Buffers must live in the BIN
/// chunk. The texture is the first base-colour texture stored as an embedded PNG.
pub fn parse_glb(bytes: &[u8], path: &Path) -> Result<GlbContents> {
    let gltf = open(bytes, path)?;
    let mesh = read_primitives(&gltf, path)?;
    let mut texture = None;
    'search: for m in gltf.meshes() {
        for p in m.primitives() {
            if let Some(info) = p.material().pbr_metallic_roughness().base_color_texture() {
                texture = Some(decode_texture(&gltf, info.texture().source(), path)?);
                break 'search;
            }
        }
    }
    Ok(GlbContents { mesh, texture })
}

/// [`parse_glb`] without decoding the texture.
pub(super) fn parse_glb_mesh(bytes: &[u8], path: &Path) -> Result<TriMesh> {
    read_primitives(&open(bytes, path)?, path)
}

fn open(bytes: &[u8], path: &Path) -> Result<gltf::Gltf> {
    if !bytes.starts_with(GLB_MAGIC) {
        return Err(MeshError::gltf(path, "not a binary glTF file (no `glTF` magic)"));
    }
    // The gltf crate subtracts the header size from the declared length unchecked (an overflow panic in
    // builds with overflow checks), so the 12-byte header is checked here first.
    let Some(declared) = bytes.get(8..12).map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]])) else {
        return Err(MeshError::gltf(path, format!("a .glb file starts with a 12-byte header, this one has {} bytes", bytes.len())));
    };
    if declared < 12 {
        return Err(MeshError::gltf(path, format!("the header declares a file of {declared} bytes, shorter than the 12-byte header")));
    }
    let unchecked = gltf::Gltf::from_slice_without_validation(bytes).map_err(|e| MeshError::gltf(path, e.to_string()))?;
    // gltf-json's validation indexes the accessor of every POSITION attribute before checking that it
    // exists (a panic), so attribute indices are checked here first.
    let root = unchecked.document.as_json();
    for (m, mesh) in root.meshes.iter().enumerate() {
        for (p, primitive) in mesh.primitives.iter().enumerate() {
            if let Some(index) = primitive.attributes.values().map(|a| a.value()).find(|&a| a >= root.accessors.len()) {
                return Err(MeshError::gltf(
                    path,
                    format!("mesh {m} primitive {p} names accessor {index}, but the file has {} accessors", root.accessors.len()),
                ));
            }
        }
    }
    let document = gltf::Document::from_json(unchecked.document.into_json()).map_err(|e| MeshError::gltf(path, e.to_string()))?;
    Ok(gltf::Gltf { document, blob: unchecked.blob })
}

fn read_primitives(gltf: &gltf::Gltf, path: &Path) -> Result<TriMesh> {
    use gltf::accessor::{DataType, Dimensions};
    let blob = gltf.blob.as_deref();
    let get = |buffer: gltf::Buffer<'_>| match buffer.source() {
        gltf::buffer::Source::Bin => blob,
        gltf::buffer::Source::Uri(_) => None,
    };
    // The gltf reader assumes valid accessor types and in-range data; check them first so that a
    // malformed file gives an error, not a panic.
    let check = |a: &gltf::Accessor<'_>, what: &str, types: &[DataType], dims: &[Dimensions]| -> Result<()> {
        if !types.contains(&a.data_type()) || !dims.contains(&a.dimensions()) {
            return Err(MeshError::gltf(
                path,
                format!("{what} accessor {} has type {:?} {:?}", a.index(), a.data_type(), a.dimensions()),
            ));
        }
        if a.count() == 0 {
            return Err(MeshError::gltf(path, format!("{what} accessor {} is empty", a.index())));
        }
        if a.sparse().is_some() {
            return Err(MeshError::gltf(
                path,
                format!("{what} accessor {} is sparse; sparse accessors are not read", a.index()),
            ));
        }
        let view = a
            .view()
            .ok_or_else(|| MeshError::gltf(path, format!("{what} accessor {} has no buffer view", a.index())))?;
        let elem = a.size();
        let stride = view.stride().unwrap_or(elem);
        let needed = (a.count() as u128 - 1) * stride as u128 + elem as u128 + a.offset() as u128;
        let available = get(view.buffer()).map_or(0, |b| b.len().saturating_sub(view.offset()).min(view.length()));
        if stride < elem || needed > available as u128 {
            return Err(MeshError::gltf(
                path,
                format!(
                    "{what} accessor {} needs {needed} bytes of its view, which has {available} in the BIN chunk",
                    a.index()
                ),
            ));
        }
        Ok(())
    };
    let missing = |what: &str| MeshError::gltf(path, format!("{what} could not be read (external or missing buffer)"));

    let mut out = TriMesh::default();
    for m in gltf.meshes() {
        for p in m.primitives() {
            let mode = p.mode();
            if !matches!(mode, gltf::mesh::Mode::Triangles | gltf::mesh::Mode::Points) {
                return Err(MeshError::gltf(
                    path,
                    format!("primitive mode {mode:?} is not read (only triangles and points)"),
                ));
            }
            let reader = p.reader(get);
            let pos_acc =
                p.get(&gltf::Semantic::Positions).ok_or_else(|| MeshError::gltf(path, "primitive without POSITION"))?;
            check(&pos_acc, "POSITION", &[DataType::F32], &[Dimensions::Vec3])?;
            let vertices: Vec<DVec3> = reader
                .read_positions()
                .ok_or_else(|| missing("POSITION"))?
                .map(|p| DVec3::from(p.map(f64::from)))
                .collect();
            let n = vertices.len() as u32;
            let faces: Vec<[u32; 3]> = if mode == gltf::mesh::Mode::Points {
                Vec::new()
            } else {
                let idx: Vec<u32> = match p.indices() {
                    Some(a) => {
                        check(&a, "index", &[DataType::U8, DataType::U16, DataType::U32], &[Dimensions::Scalar])?;
                        reader.read_indices().ok_or_else(|| missing("indices"))?.into_u32().collect()
                    }
                    None => (0..n).collect(),
                };
                if !idx.len().is_multiple_of(3) {
                    return Err(MeshError::gltf(
                        path,
                        format!("{} triangle indices is not a multiple of 3", idx.len()),
                    ));
                }
                idx.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
            };
            let colors = match p.get(&gltf::Semantic::Colors(0)) {
                Some(a) => {
                    check(
                        &a,
                        "COLOR_0",
                        &[DataType::U8, DataType::U16, DataType::F32],
                        &[Dimensions::Vec3, Dimensions::Vec4],
                    )?;
                    Some(reader.read_colors(0).ok_or_else(|| missing("COLOR_0"))?.into_rgb_f32().collect::<Vec<_>>())
                }
                None => None,
            };
            let uvs = match p.get(&gltf::Semantic::TexCoords(0)) {
                Some(a) => {
                    check(&a, "TEXCOORD_0", &[DataType::U8, DataType::U16, DataType::F32], &[Dimensions::Vec2])?;
                    Some(reader.read_tex_coords(0).ok_or_else(|| missing("TEXCOORD_0"))?.into_f32().collect::<Vec<_>>())
                }
                None => None,
            };
            let part = TriMesh { vertices, faces, colors, uvs };
            part.validate()?;
            if out.vertices.len() as u64 + part.vertices.len() as u64 > u32::MAX as u64 {
                return Err(MeshError::TooLarge {
                    what: "the merged mesh's vertex indices",
                    bytes: out.vertices.len() as u64 + part.vertices.len() as u64,
                    limit: u32::MAX as u64,
                });
            }
            out.merge(&part);
        }
    }
    out.validate()?;
    Ok(out)
}

fn decode_texture(gltf: &gltf::Gltf, image: gltf::Image<'_>, path: &Path) -> Result<RgbTexture> {
    match image.source() {
        gltf::image::Source::View { view, mime_type } => {
            if mime_type != "image/png" {
                return Err(MeshError::gltf(
                    path,
                    format!("texture is {mime_type}; only embedded PNG textures are read"),
                ));
            }
            if !matches!(view.buffer().source(), gltf::buffer::Source::Bin) {
                return Err(MeshError::gltf(path, "texture image lives in an external buffer"));
            }
            let bytes = gltf
                .blob
                .as_deref()
                .and_then(|b| b.get(view.offset()..view.offset().checked_add(view.length())?))
                .ok_or_else(|| MeshError::gltf(path, "texture image view lies outside the BIN chunk"))?;
            RgbTexture::from_png(bytes)
        }
        gltf::image::Source::Uri { .. } => Err(MeshError::gltf(path, "texture image is an external file")),
    }
}
