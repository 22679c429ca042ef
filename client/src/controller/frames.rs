//! Frame sources for the simulated controller: a synthetic scene whose arm moves from chunk to chunk
//! (primary camera: the arm from the side; wrist camera: the object approaching the gripper), or a
//! folder of PNG files played in name order.

use std::path::{Path, PathBuf};

/// Why a frame folder could not be read.
#[derive(Debug, thiserror::Error)]
pub enum FrameSourceError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: {source}")]
    Png { path: PathBuf, source: png::DecodingError },
    #[error("no .png files in {0}")]
    Empty(PathBuf),
    #[error("{path}: unsupported PNG colour type {kind}")]
    Unsupported { path: PathBuf, kind: String },
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> FrameSourceError + '_ {
    move |source| FrameSourceError::Io { path: path.to_path_buf(), source }
}

fn png_err(path: &Path) -> impl FnOnce(png::DecodingError) -> FrameSourceError + '_ {
    move |source| FrameSourceError::Png { path: path.to_path_buf(), source }
}

/// One time step's camera images (HWC RGB u8 each) and proprio.
pub struct Snapshot {
    pub views: Vec<(u32, u32, Vec<u8>)>, // (height, width, bytes)
    pub proprio: Vec<f32>,
}

pub enum FrameSource {
    Synthetic { size: u32, views: usize, proprio_dim: usize },
    Pngs { frames: Vec<Vec<(u32, u32, Vec<u8>)>>, proprio_dim: usize },
}

impl FrameSource {
    pub fn synthetic(size: u32, views: usize, proprio_dim: usize) -> FrameSource {
        FrameSource::Synthetic { size, views, proprio_dim }
    }

    /// Loads `dir/*.png` (sorted by name; each file is one time step, the same image for every view), or
    /// `dir/<view>/*.png` for each sub-folder (sorted; sub-folder i is view i).
    pub fn pngs(dir: &Path, proprio_dim: usize) -> Result<FrameSource, FrameSourceError> {
        let mut subdirs: Vec<PathBuf> = std::fs::read_dir(dir)
            .map_err(io_err(dir))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_dir())
            .collect();
        subdirs.sort();
        let per_view: Vec<Vec<PathBuf>> = if subdirs.is_empty() {
            vec![png_files(dir)?]
        } else {
            subdirs.iter().map(|d| png_files(d)).collect::<Result<_, _>>()?
        };
        let steps = per_view.iter().map(|v| v.len()).min().unwrap_or(0);
        if steps == 0 {
            return Err(FrameSourceError::Empty(dir.to_path_buf()));
        }
        let mut frames = Vec::with_capacity(steps);
        for t in 0..steps {
            let views = per_view.iter().map(|files| read_png_rgb(&files[t])).collect::<Result<_, _>>()?;
            frames.push(views);
        }
        Ok(FrameSource::Pngs { frames, proprio_dim })
    }

    /// The snapshot at time step `t` (chunk index within the episode) of episode `episode`.
    pub fn snapshot(&self, episode: u64, t: u64) -> Snapshot {
        match self {
            FrameSource::Synthetic { size, views, proprio_dim } => {
                let phase = t as f32 * 0.35 + episode as f32 * 1.7;
                let views = (0..*views)
                    .map(|v| {
                        (*size, *size, if v == 0 { render_side(*size, phase) } else { render_wrist(*size, phase) })
                    })
                    .collect();
                Snapshot { views, proprio: arm_proprio(phase, *proprio_dim) }
            }
            FrameSource::Pngs { frames, proprio_dim } => {
                let f = &frames[(t as usize) % frames.len()];
                Snapshot { views: f.clone(), proprio: arm_proprio(t as f32 * 0.35, *proprio_dim) }
            }
        }
    }
}

fn png_files(dir: &Path) -> Result<Vec<PathBuf>, FrameSourceError> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(io_err(dir))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x.eq_ignore_ascii_case("png")))
        .collect();
    v.sort();
    Ok(v)
}

/// Decodes a PNG into (height, width, RGB u8); gray and alpha are converted.
fn read_png_rgb(path: &Path) -> Result<(u32, u32, Vec<u8>), FrameSourceError> {
    let file = std::fs::File::open(path).map_err(io_err(path))?;
    let mut decoder = png::Decoder::new(std::io::BufReader::new(file));
    decoder.set_transformations(png::Transformations::normalize_to_color8());
    let mut reader = decoder.read_info().map_err(png_err(path))?;
    let mut buf = vec![0u8; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).map_err(png_err(path))?;
    let (w, h) = (info.width, info.height);
    let px = (w * h) as usize;
    let rgb = match info.color_type {
        png::ColorType::Rgb => buf[..px * 3].to_vec(),
        png::ColorType::Rgba => buf[..px * 4].chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]).collect(),
        png::ColorType::Grayscale => buf[..px].iter().flat_map(|&g| [g, g, g]).collect(),
        png::ColorType::GrayscaleAlpha => buf[..px * 2].chunks_exact(2).flat_map(|p| [p[0], p[0], p[0]]).collect(),
        other => return Err(FrameSourceError::Unsupported { path: path.to_path_buf(), kind: format!("{other:?}") }),
    };
    Ok((h, w, rgb))
}

/// Joint-like proprio for the arm at `phase`: sines of the shoulder/elbow angles, a gripper value.
fn arm_proprio(phase: f32, dim: usize) -> Vec<f32> {
    (0..dim)
        .map(|i| match i {
            _ if i + 1 == dim => {
                if phase.sin() > 0.0 {
                    1.0
                } else {
                    -1.0
                }
            }
            _ => (phase * (0.5 + 0.25 * i as f32) + i as f32).sin() * 0.5,
        })
        .collect()
}

/// Primary camera: a table, a red cube, and a two-link grey arm whose angles follow `phase`.
fn render_side(size: u32, phase: f32) -> Vec<u8> {
    let s = size as f32;
    let base = (0.2 * s, 0.85 * s);
    let a1 = -1.1 + 0.35 * phase.sin();
    let a2 = 0.9 + 0.5 * (phase * 1.3).cos();
    let l = 0.33 * s;
    let elbow = (base.0 + l * a1.cos(), base.1 + l * a1.sin());
    let tip = (elbow.0 + l * (a1 + a2).cos(), elbow.1 + l * (a1 + a2).sin());
    let cube = (0.7 * s, 0.72 * s, 0.07 * s);
    let mut out = Vec::with_capacity((size * size * 3) as usize);
    for y in 0..size {
        for x in 0..size {
            let p = (x as f32, y as f32);
            let mut c = if p.1 > 0.75 * s { [150, 110, 70] } else { [200, 210, 225] };
            if (p.0 - cube.0).abs() < cube.2 && (p.1 - cube.1).abs() < cube.2 {
                c = [200, 30, 30];
            }
            if seg_dist(p, base, elbow) < 0.035 * s || seg_dist(p, elbow, tip) < 0.03 * s {
                c = [90, 90, 100];
            }
            if ((p.0 - tip.0).powi(2) + (p.1 - tip.1).powi(2)).sqrt() < 0.045 * s {
                c = [40, 40, 40];
            }
            out.extend_from_slice(&c);
        }
    }
    out
}

/// Wrist camera: the cube grows and slides as the gripper approaches it; gripper fingers at the edges.
fn render_wrist(size: u32, phase: f32) -> Vec<u8> {
    let s = size as f32;
    let half = (0.15 + 0.1 * (phase * 0.7).sin().abs()) * s;
    let cx = 0.5 * s + 0.2 * s * (phase * 0.9).cos();
    let cy = 0.55 * s;
    let mut out = Vec::with_capacity((size * size * 3) as usize);
    for y in 0..size {
        for x in 0..size {
            let (fx, fy) = (x as f32, y as f32);
            let mut c = [150u8, 110, 70];
            if (fx - cx).abs() < half && (fy - cy).abs() < half {
                c = [200, 30, 30];
            }
            if fy > 0.8 * s && !(0.3 * s..0.7 * s).contains(&fx) {
                c = [60, 60, 60];
            }
            out.extend_from_slice(&c);
        }
    }
    out
}

fn seg_dist(p: (f32, f32), a: (f32, f32), b: (f32, f32)) -> f32 {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let len2 = (dx * dx + dy * dy).max(1e-6);
    let t = (((p.0 - a.0) * dx + (p.1 - a.1) * dy) / len2).clamp(0.0, 1.0);
    ((p.0 - a.0 - t * dx).powi(2) + (p.1 - a.1 - t * dy).powi(2)).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn synthetic_frames_change_between_chunks() {
        let src = FrameSource::synthetic(64, 2, 8);
        let (a, b) = (src.snapshot(0, 0), src.snapshot(0, 1));
        assert_eq!(a.views.len(), 2);
        assert_eq!(a.views[0].2.len(), 64 * 64 * 3);
        assert_ne!(a.views[0].2, b.views[0].2);
        assert_ne!(a.views[1].2, b.views[1].2);
        assert_eq!(a.proprio.len(), 8);
    }
}
