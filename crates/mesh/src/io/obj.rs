//! Wavefront OBJ: `v x y z [r g b]`, `vt u t`, `f a/a b/b c/c` (1-based).

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::Path;

use glam::DVec3;

use super::{read_file, v_down_to_up, v_up_to_down, write_atomic};
use crate::{MeshError, Result, TriMesh};

/// The OBJ text of `mesh`: one `v` line per vertex (with `r g b` when it has colours), one `vt` per
/// vertex when it has texture coordinates (v flipped to OBJ's v-up, see [`crate::io`]), then the faces.
///
/// Numbers are printed as the shortest decimal that parses back to the same f64 / f32, so
/// [`parse_obj`] recovers positions, colours and faces exactly.
pub fn obj_to_string(mesh: &TriMesh) -> Result<String> {
    mesh.validate()?;
    let mut s = String::with_capacity(40 * mesh.vertices.len() + 24 * mesh.faces.len() + 64);
    write_obj_text(&mut s, mesh).expect("formatting into a String cannot fail");
    Ok(s)
}

fn write_obj_text(s: &mut String, mesh: &TriMesh) -> std::fmt::Result {
    writeln!(s, "# TerraMesh mesh: {} vertices, {} faces", mesh.vertices.len(), mesh.faces.len())?;
    match &mesh.colors {
        Some(colors) => {
            for (v, c) in mesh.vertices.iter().zip(colors) {
                writeln!(s, "v {} {} {} {} {} {}", v.x, v.y, v.z, c[0], c[1], c[2])?;
            }
        }
        None => {
            for v in &mesh.vertices {
                writeln!(s, "v {} {} {}", v.x, v.y, v.z)?;
            }
        }
    }
    if let Some(uvs) = &mesh.uvs {
        for uv in uvs {
            writeln!(s, "vt {} {}", uv[0], v_down_to_up(uv[1]))?;
        }
        for f in &mesh.faces {
            let [a, b, c] = f.map(|i| i as u64 + 1);
            writeln!(s, "f {a}/{a} {b}/{b} {c}/{c}")?;
        }
    } else {
        for f in &mesh.faces {
            let [a, b, c] = f.map(|i| i as u64 + 1);
            writeln!(s, "f {a} {b} {c}")?;
        }
    }
    Ok(())
}

/// Writes `mesh` as OBJ (atomically).
pub fn write_obj(path: &Path, mesh: &TriMesh) -> Result<()> {
    write_atomic(path, obj_to_string(mesh)?.as_bytes())
}

/// Reads an OBJ file.
pub fn read_obj(path: &Path) -> Result<TriMesh> {
    let bytes = read_file(path)?;
    let text = std::str::from_utf8(&bytes).map_err(|e| {
        let line = bytes[..e.valid_up_to()].iter().filter(|&&b| b == b'\n').count() + 1;
        MeshError::parse(path, line, "file is not UTF-8 text")
    })?;
    parse_obj(text, path)
}

/// One face corner: position index and optional texture-coordinate index (both 0-based).
type Corner = (u32, Option<u32>);
/// A face corner as written in the file (1-based or negative).
type RawCorner = (i64, Option<i64>);

/// Parses OBJ text; `path` is only used in error messages.
///
/// Reads `v` (3 or 4 numbers, or 6 / 7 with an RGB(A) colour), `vt` and `f` (corners `i`, `i/t`,
/// `i//n`, `i/t/n`, negative indices relative to the end, polygons split into a triangle fan); other
/// statements (`vn`, `o`, `g`, `s`, `usemtl`, `mtllib`, `l`, ...) are ignored. Colours are kept when every
/// vertex has one. Texture coordinates are kept when every face corner names one: if each corner's
/// `vt` index equals its `v` index they map one to one; otherwise every distinct (v, vt) pair becomes
/// its own vertex, in order of first use. Malformed numbers, indices out of range, non-finite
/// positions and faces with fewer than three corners are [`MeshError::Parse`] errors with the line.
pub fn parse_obj(text: &str, path: &Path) -> Result<TriMesh> {
    let mut positions: Vec<DVec3> = Vec::new();
    let mut colors: Vec<[f32; 3]> = Vec::new();
    let mut texcoords: Vec<[f32; 2]> = Vec::new();
    // Face corners are resolved once the whole file is read, since positive indices may point ahead.
    let mut triangles: Vec<([RawCorner; 3], usize)> = Vec::new();
    let mut counts_at_face: Vec<(usize, usize)> = Vec::new();
    let mut polygon: Vec<RawCorner> = Vec::new();

    for (i, raw) in text.lines().enumerate() {
        let line_no = i + 1;
        let content = raw.split('#').next().unwrap_or("").trim();
        let mut tokens = content.split_whitespace();
        let Some(keyword) = tokens.next() else { continue };
        match keyword {
            "v" => {
                let toks: Vec<&str> = tokens.collect();
                let pos = |k: usize| parse_f64(toks[k], path, line_no);
                let p = match toks.len() {
                    3 | 4 | 6 | 7 => DVec3::new(pos(0)?, pos(1)?, pos(2)?),
                    n => {
                        return Err(MeshError::parse(
                            path,
                            line_no,
                            format!("`v` needs x y z [w] or x y z r g b [a], found {n} numbers"),
                        ));
                    }
                };
                if !p.is_finite() {
                    return Err(MeshError::parse(path, line_no, format!("vertex {} is not finite", positions.len())));
                }
                if toks.len() >= 6 {
                    // Colours are parsed as f32 directly so that f32 decimals round-trip exactly.
                    let c = [
                        parse_f32(toks[3], path, line_no)?,
                        parse_f32(toks[4], path, line_no)?,
                        parse_f32(toks[5], path, line_no)?,
                    ];
                    if toks.len() == 7 {
                        parse_f32(toks[6], path, line_no)?;
                    }
                    if !c.iter().all(|x| x.is_finite()) {
                        return Err(MeshError::parse(path, line_no, format!("the colour of vertex {} is not finite", positions.len())));
                    }
                    // Only a colour for every vertex is kept; pad so the index stays aligned.
                    colors.resize(positions.len(), [f32::NAN; 3]);
                    colors.push(c);
                }
                positions.push(p);
            }
            "vt" => {
                let toks: Vec<&str> = tokens.collect();
                if toks.is_empty() || toks.len() > 3 {
                    return Err(MeshError::parse(
                        path,
                        line_no,
                        format!("`vt` needs u [v [w]], found {} numbers", toks.len()),
                    ));
                }
                let u = parse_f32(toks[0], path, line_no)?;
                let t = match toks.get(1) {
                    Some(tok) => parse_f64(tok, path, line_no)?,
                    None => 0.0,
                };
                if let Some(tok) = toks.get(2) {
                    parse_f64(tok, path, line_no)?;
                }
                texcoords.push([u, v_up_to_down(t)]);
            }
            "f" => {
                polygon.clear();
                for tok in tokens {
                    polygon.push(parse_corner(tok, path, line_no)?);
                }
                if polygon.len() < 3 {
                    return Err(MeshError::parse(
                        path,
                        line_no,
                        format!("a face needs at least 3 corners, found {}", polygon.len()),
                    ));
                }
                for k in 1..polygon.len() - 1 {
                    triangles.push(([polygon[0], polygon[k], polygon[k + 1]], line_no));
                    counts_at_face.push((positions.len(), texcoords.len()));
                }
            }
            _ => {}
        }
    }

    let n_v = positions.len();
    let n_vt = texcoords.len();
    let mut faces_corners: Vec<[Corner; 3]> = Vec::with_capacity(triangles.len());
    for ((tri, line_no), (nv_here, nvt_here)) in triangles.iter().zip(&counts_at_face) {
        let mut out = [(0u32, None); 3];
        for (slot, &(vi, ti)) in out.iter_mut().zip(tri) {
            let v = resolve_index(vi, n_v, *nv_here).ok_or_else(|| {
                MeshError::parse(path, *line_no, format!("vertex index {vi} is out of range ({n_v} vertices)"))
            })?;
            let t = match ti {
                Some(ti) => Some(resolve_index(ti, n_vt, *nvt_here).ok_or_else(|| {
                    MeshError::parse(
                        path,
                        *line_no,
                        format!("texture index {ti} is out of range ({n_vt} texture coordinates)"),
                    )
                })?),
                None => None,
            };
            *slot = (v, t);
        }
        faces_corners.push(out);
    }

    let colors = (!colors.is_empty() && colors.len() == n_v && colors.iter().all(|c| !c[0].is_nan())).then_some(colors);
    let all_textured = !faces_corners.is_empty() && faces_corners.iter().flatten().all(|c| c.1.is_some());
    let mesh = if !all_textured {
        TriMesh {
            vertices: positions,
            faces: faces_corners.iter().map(|f| f.map(|c| c.0)).collect(),
            colors,
            uvs: None,
        }
    } else if n_vt == n_v && faces_corners.iter().flatten().all(|c| c.1 == Some(c.0)) {
        TriMesh {
            vertices: positions,
            faces: faces_corners.iter().map(|f| f.map(|c| c.0)).collect(),
            colors,
            uvs: Some(texcoords),
        }
    } else {
        split_by_texcoord(&positions, colors.as_deref(), &texcoords, &faces_corners)
    };
    mesh.validate()?;
    Ok(mesh)
}

/// Makes one vertex per distinct (position, texture coordinate) pair, in order of first use.
fn split_by_texcoord(
    positions: &[DVec3],
    colors: Option<&[[f32; 3]]>,
    texcoords: &[[f32; 2]],
    faces: &[[Corner; 3]],
) -> TriMesh {
    let mut index: HashMap<(u32, u32), u32> = HashMap::new();
    let mut vertices = Vec::new();
    let mut new_colors = Vec::new();
    let mut uvs = Vec::new();
    let mut out_faces = Vec::with_capacity(faces.len());
    for f in faces {
        let tri = f.map(|(v, t)| {
            let t = t.unwrap_or(0);
            *index.entry((v, t)).or_insert_with(|| {
                vertices.push(positions[v as usize]);
                if let Some(c) = colors {
                    new_colors.push(c[v as usize]);
                }
                uvs.push(texcoords[t as usize]);
                (vertices.len() - 1) as u32
            })
        });
        out_faces.push(tri);
    }
    TriMesh { vertices, faces: out_faces, colors: colors.map(|_| new_colors), uvs: Some(uvs) }
}

/// A 1-based (or negative, relative to `count_so_far`) OBJ index as a 0-based index below `total`.
fn resolve_index(i: i64, total: usize, count_so_far: usize) -> Option<u32> {
    let zero_based = if i > 0 { i - 1 } else { count_so_far as i64 + i };
    (zero_based >= 0 && (zero_based as u64) < total as u64 && zero_based <= u32::MAX as i64)
        .then_some(zero_based as u32)
}

fn parse_corner(tok: &str, path: &Path, line_no: usize) -> Result<RawCorner> {
    let mut parts = tok.split('/');
    let bad = || MeshError::parse(path, line_no, format!("`{tok}` is not a face corner (i, i/t, i//n or i/t/n)"));
    let v = parts.next().and_then(|p| p.parse::<i64>().ok()).filter(|&v| v != 0).ok_or_else(bad)?;
    let t = match parts.next() {
        None | Some("") => None,
        Some(p) => Some(p.parse::<i64>().ok().filter(|&t| t != 0).ok_or_else(bad)?),
    };
    if let Some(n) = parts.next()
        && !n.is_empty()
        && n.parse::<i64>().is_err()
    {
        return Err(bad());
    }
    if parts.next().is_some() {
        return Err(bad());
    }
    Ok((v, t))
}

fn parse_f64(tok: &str, path: &Path, line_no: usize) -> Result<f64> {
    tok.parse::<f64>().map_err(|_| MeshError::parse(path, line_no, format!("`{tok}` is not a number")))
}

fn parse_f32(tok: &str, path: &Path, line_no: usize) -> Result<f32> {
    tok.parse::<f32>().map_err(|_| MeshError::parse(path, line_no, format!("`{tok}` is not a number")))
}
