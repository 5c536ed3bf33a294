//! The 3-D (t, h, w) M-RoPE positions transformers' `get_rope_index` gives a prompt.
//!
//! Text tokens advance all three axes together. The `t×lh×lw` tokens of an image share the
//! image's start position `s` on the t axis and take `s + row` / `s + col` on the h / w axes;
//! the text after the image resumes at the largest position used plus one.

use anyhow::{bail, Result};

/// Positions of one unpadded prompt, one entry per token on each axis.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RopePositions {
    pub axes: [Vec<i64>; 3],
    /// Position of the first generated token (max over all positions + 1).
    pub next: i64,
}

impl RopePositions {
    /// transformers' `rope_delta` for an unpadded row: `next - len`.
    pub fn delta(&self) -> i64 {
        self.next - self.axes[0].len() as i64
    }
}

/// `grids` are the `[t, h, w]` patch grids of the images in prompt order; each image is one run
/// of `t*(h/merge)*(w/merge)` consecutive `image_token_id` tokens.
pub fn rope_positions(
    ids: &[u32],
    image_token_id: u32,
    grids: &[[usize; 3]],
    merge: usize,
) -> Result<RopePositions> {
    let mut axes: [Vec<i64>; 3] = Default::default();
    let mut next: i64 = 0;
    let mut images = grids.iter();
    let mut i = 0;
    while i < ids.len() {
        if ids[i] != image_token_id {
            for axis in &mut axes {
                axis.push(next);
            }
            next += 1;
            i += 1;
            continue;
        }
        let run = ids[i..]
            .iter()
            .take_while(|&&t| t == image_token_id)
            .count();
        let Some(&[t, h, w]) = images.next() else {
            bail!(
                "the prompt has more image-token runs than the {} image(s) given",
                grids.len()
            );
        };
        let (lh, lw) = (h / merge, w / merge);
        if run != t * lh * lw {
            bail!(
                "an image-token run has {run} tokens, but its image grid [{t}, {h}, {w}] needs {}",
                t * lh * lw
            );
        }
        // Still images advance t by 0 per frame (transformers' second_per_grid_t = 0 for
        // images); an image is one temporal frame anyway.
        for _ in 0..t {
            for r in 0..lh {
                for c in 0..lw {
                    axes[0].push(next);
                    axes[1].push(next + r as i64);
                    axes[2].push(next + c as i64);
                }
            }
        }
        next += lh.max(lw) as i64;
        i += run;
    }
    if images.next().is_some() {
        bail!(
            "{} image(s) given but the prompt has fewer image-token runs",
            grids.len()
        );
    }
    Ok(RopePositions { axes, next })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_transformers_example() {
        // [t,t,t,vstart, 15×img (lh=3, lw=5), vend,t,t,t], from the transformers example.
        let mut ids = vec![1, 1, 1, 310];
        ids.extend([312; 15]);
        ids.extend([311, 1, 1, 1]);
        let pos = rope_positions(&ids, 312, &[[1, 6, 10]], 2).unwrap();
        let mut t = vec![0, 1, 2, 3];
        t.extend([4; 15]);
        t.extend([9, 10, 11, 12]);
        assert_eq!(pos.axes[0], t);
        let mut h = vec![0, 1, 2, 3];
        for r in 0..3 {
            h.extend([4 + r; 5]);
        }
        h.extend([9, 10, 11, 12]);
        assert_eq!(pos.axes[1], h);
        let mut w = vec![0, 1, 2, 3];
        for _ in 0..3 {
            w.extend(4..9);
        }
        w.extend([9, 10, 11, 12]);
        assert_eq!(pos.axes[2], w);
        assert_eq!(pos.delta(), -10);
    }

    #[test]
    fn mismatched_images_are_errors() {
        let ids = [1, 312, 312, 2];
        assert!(rope_positions(&ids, 312, &[], 2).is_err());
        assert!(rope_positions(&ids, 312, &[[1, 4, 4]], 2).is_err());
        assert!(rope_positions(&[1, 2], 312, &[[1, 2, 2]], 2).is_err());
        let text = rope_positions(&[5, 6, 7], 312, &[], 2).unwrap();
        assert_eq!((text.axes[1].clone(), text.delta()), (vec![0, 1, 2], 0));
    }
}
