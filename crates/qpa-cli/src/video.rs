//! `qpa eval --video DIR`: an evaluation episode as an animated PNG (APNG; browsers play it, and a decoder
//! that does not know animation shows its first frame), one frame per step. A DMC episode is rendered
//! with MuJoCo from its physics states (`jax_env.render.render_frames`, the labelling page's renderer; GL
//! backend from `MUJOCO_GL`); a nav2d episode is drawn: the arena, the goal, the path so far and the agent.

use std::path::Path;

use anyhow::{Context, Result, bail};

use qpa_train::saved_eval::Episode;

/// Frames per second of the animation (DMC's control step is 25 ms; 30 fps plays close to real time).
pub const FPS: u16 = 30;
/// A frame's size.
pub const WIDTH: u32 = 160;
pub const HEIGHT: u32 = 120;

/// Write `episode` of `task` to `path` as an animated PNG; returns the number of frames (its steps).
pub fn write_episode(path: &Path, task: &str, episode: &Episode) -> Result<usize> {
    let t = episode.len();
    if t == 0 {
        bail!("{task}: the episode to draw has no step");
    }
    let frames = match task {
        "nav2d" => (0..t).map(|k| nav2d_frame(episode, k)).collect(),
        _ if episode.state_dim > 0 => mujoco_frames(task, episode)?,
        _ => bail!("{task}: its environments report no physics state to render (--video draws nav2d and the DMC tasks)"),
    };
    write_apng(path, WIDTH, HEIGHT, &frames)?;
    Ok(frames.len())
}

#[cfg(feature = "python-bridge")]
fn mujoco_frames(task: &str, ep: &Episode) -> Result<Vec<Vec<u8>>> {
    let python_path = qpa_train::envs::python_path();
    let rgb = qpa_env::python::render_frames(&python_path, task, &ep.states, ep.len(), ep.state_dim, WIDTH, HEIGHT)
        .with_context(|| format!("rendering {task}"))?;
    Ok(rgb.chunks_exact((WIDTH * HEIGHT * 3) as usize).map(<[u8]>::to_vec).collect())
}

#[cfg(not(feature = "python-bridge"))]
fn mujoco_frames(task: &str, _: &Episode) -> Result<Vec<Vec<u8>>> {
    bail!("rendering {task} needs a build with Python (the `python` feature)")
}

/// Frame `k` of a nav2d episode (observations are positions / 10): the arena's border, the goal (green),
/// the start (grey), the path up to step `k` (blue) and the agent there (red), on white.
fn nav2d_frame(ep: &Episode, k: usize) -> Vec<u8> {
    use qpa_env::nav2d::{BOUND, GOAL, START};
    let (w, h) = (WIDTH as i64, HEIGHT as i64);
    let side = h.min(w) - 8;
    let (x0, y0) = ((w - side) / 2, (h - side) / 2);
    // arena coordinates [-BOUND, BOUND]² to pixels, y up
    let px = |p: [f32; 2]| {
        let f = |v: f32| ((v + BOUND) / (2.0 * BOUND) * (side - 1) as f32).round() as i64;
        (x0 + f(p[0]), y0 + side - 1 - f(p[1]))
    };
    let mut img = vec![255u8; (w * h * 3) as usize];
    let mut put = |(x, y): (i64, i64), c: [u8; 3]| {
        if (0..w).contains(&x) && (0..h).contains(&y) {
            let i = ((y * w + x) * 3) as usize;
            img[i..i + 3].copy_from_slice(&c);
        }
    };
    for i in 0..side {
        for (x, y) in [(x0 + i, y0), (x0 + i, y0 + side - 1), (x0, y0 + i), (x0 + side - 1, y0 + i)] {
            put((x, y), [160, 160, 160]);
        }
    }
    let dot = |put: &mut dyn FnMut((i64, i64), [u8; 3]), (x, y): (i64, i64), r: i64, c: [u8; 3]| {
        for dy in -r..=r {
            for dx in -r..=r {
                put((x + dx, y + dy), c);
            }
        }
    };
    dot(&mut put, px(GOAL), 3, [30, 160, 60]);
    dot(&mut put, px(START), 2, [150, 150, 150]);
    let pos = |j: usize| [ep.next_obs[j * ep.obs_dim] * BOUND, ep.next_obs[j * ep.obs_dim + 1] * BOUND];
    let mut from = px(START);
    for j in 0..=k {
        let to = px(pos(j));
        let steps = (to.0 - from.0).abs().max((to.1 - from.1).abs()).max(1);
        for s in 0..=steps {
            put((from.0 + (to.0 - from.0) * s / steps, from.1 + (to.1 - from.1) * s / steps), [40, 90, 220]);
        }
        from = to;
    }
    dot(&mut put, from, 2, [220, 40, 40]);
    img
}

/// 8-bit RGB `frames` (`[h, w, 3]` each) as an animated PNG at `path`, [`FPS`] frames a second, looping.
fn write_apng(path: &Path, width: u32, height: u32, frames: &[Vec<u8>]) -> Result<()> {
    let file = std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), width, height);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let err = |e: png::EncodingError| anyhow::anyhow!("cannot write {}: {e}", path.display());
    enc.set_animated(frames.len() as u32, 0).map_err(err)?;
    enc.set_frame_delay(1, FPS).map_err(err)?;
    let mut out = enc.write_header().map_err(err)?;
    for f in frames {
        out.write_image_data(f).map_err(err)?;
    }
    out.finish().map_err(err)
}
