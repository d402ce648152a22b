//! Triangle meshes: loading (OBJ; PLY to come) and the parry3d shape for queries.

use anyhow::{bail, Context, Result};
use std::path::Path;

/// An indexed triangle mesh in metres.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    pub vertices: Vec<[f32; 3]>,
    pub triangles: Vec<[u32; 3]>,
}

impl Mesh {
    /// Loads a Wavefront OBJ: `v` and `f` lines (polygons fan-triangulated, `v/vt/vn` and negative
    /// indices accepted); everything else is ignored.
    pub fn load_obj(path: &Path) -> Result<Mesh> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        Self::parse_obj(&text).with_context(|| format!("parsing {}", path.display()))
    }

    pub fn parse_obj(text: &str) -> Result<Mesh> {
        let mut m = Mesh::default();
        for (ln, line) in text.lines().enumerate() {
            let mut it = line.split_whitespace();
            match it.next() {
                Some("v") => {
                    let mut p = [0f32; 3];
                    for c in &mut p {
                        *c = it
                            .next()
                            .context("short vertex")?
                            .parse()
                            .with_context(|| format!("line {}", ln + 1))?;
                    }
                    m.vertices.push(p);
                }
                Some("f") => {
                    let nv = m.vertices.len() as i64;
                    let idx: Vec<u32> = it
                        .map(|tok| {
                            let i: i64 = tok.split('/').next().unwrap_or("").parse()?;
                            let i = if i < 0 { nv + i } else { i - 1 };
                            if i < 0 || i >= nv {
                                bail!("face index {tok} out of range on line {}", ln + 1);
                            }
                            Ok(i as u32)
                        })
                        .collect::<Result<_>>()?;
                    for k in 1..idx.len().saturating_sub(1) {
                        m.triangles.push([idx[0], idx[k], idx[k + 1]]);
                    }
                }
                _ => {}
            }
        }
        if m.triangles.is_empty() {
            bail!("mesh has no faces");
        }
        Ok(m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn parses_quads_and_slashes() {
        let m = Mesh::parse_obj("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1/1/1 2/2/2 3/3/3 -1\n")
            .unwrap();
        assert_eq!(m.vertices.len(), 4);
        assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3]]);
    }
}
