//! Depth and mask PNGs.

use super::*;

/// The largest image read: 4096 × 4096 pixels, more than any depth camera's frame (the header
/// alone decides how much is allocated, so a few bytes could otherwise ask for gigabytes).
pub const MAX_PNG_PIXELS: u64 = 4096 * 4096;

fn decode_png(bytes: &[u8]) -> Result<(png::OutputInfo, Vec<u8>), String> {
    let mut dec = png::Decoder::new(std::io::Cursor::new(bytes));
    dec.set_transformations(png::Transformations::IDENTITY);
    let mut reader = dec
        .read_info()
        .map_err(|e| format!("not a readable PNG: {e}"))?;
    let (w, h) = (reader.info().width, reader.info().height);
    if w as u64 * h as u64 > MAX_PNG_PIXELS {
        return Err(format!(
            "the PNG claims {w}x{h} pixels, more than the {MAX_PNG_PIXELS} read"
        ));
    }
    let mut buf = vec![0u8; reader.output_buffer_size()];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| format!("corrupt PNG: {e}"))?;
    buf.truncate(info.buffer_size());
    Ok((info, buf))
}

/// Reads a single-channel 16-bit PNG (depth in sensor units).
pub fn read_depth_png(path: &Path) -> Result<DepthImage, InputError> {
    parse_depth_png(&read_file(path)?).map_err(|r| malformed(path, r))
}

/// [`read_depth_png`] of a file's bytes.
pub fn parse_depth_png(bytes: &[u8]) -> Result<DepthImage, String> {
    let (info, buf) = decode_png(bytes)?;
    if info.color_type != png::ColorType::Grayscale || info.bit_depth != png::BitDepth::Sixteen {
        return Err(format!(
            "depth PNG must be 16-bit grayscale, this one is {:?} {:?}",
            info.color_type, info.bit_depth
        ));
    }
    let (w, h) = (info.width as usize, info.height as usize);
    let data: Vec<u16> = buf
        .chunks_exact(2)
        .take(w * h)
        .map(|c| u16::from_be_bytes([c[0], c[1]]))
        .collect();
    if data.len() != w * h {
        return Err("PNG data shorter than its size".into());
    }
    Ok(DepthImage {
        width: w,
        height: h,
        data,
    })
}

/// A workspace mask (`--workspace-mask`): one byte per pixel of a depth image of its size,
/// nonzero = keep. Read once; a depth image of another size cannot use it.
#[derive(Debug, Clone, PartialEq)]
pub struct WorkspaceMask {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl WorkspaceMask {
    /// Reads a mask PNG ([`read_mask_png`]).
    pub fn read(path: &Path) -> Result<WorkspaceMask, InputError> {
        let (width, height, data) = read_mask_png(path)?;
        Ok(WorkspaceMask {
            width,
            height,
            data,
        })
    }

    /// The mask for a depth image of `width × height`, or `None` when the sizes differ.
    /// Allocates nothing (for frames that arrive while serving).
    pub fn for_size(&self, width: usize, height: usize) -> Option<&[u8]> {
        ((width, height) == (self.width, self.height)).then_some(&self.data[..])
    }

    /// [`WorkspaceMask::for_size`] for a depth file: a size mismatch is an error naming both
    /// sizes and the mask's `path`.
    pub fn fit(&self, path: &Path, width: usize, height: usize) -> Result<&[u8], InputError> {
        self.for_size(width, height).ok_or_else(|| {
            malformed(
                path,
                format!(
                    "mask is {}×{}, the depth image is {width}×{height}",
                    self.width, self.height
                ),
            )
        })
    }
}

/// Reads a mask PNG of any type: a pixel is kept when any of its channels (alpha excluded) is
/// nonzero. Returns (width, height, one byte per pixel, 0 or 1).
pub fn read_mask_png(path: &Path) -> Result<(usize, usize, Vec<u8>), InputError> {
    parse_mask_png(&read_file(path)?).map_err(|r| malformed(path, r))
}

/// [`read_mask_png`] of a file's bytes.
pub fn parse_mask_png(bytes: &[u8]) -> Result<(usize, usize, Vec<u8>), String> {
    let (info, buf) = decode_png(bytes)?;
    let (w, h) = (info.width as usize, info.height as usize);
    if info.bit_depth != png::BitDepth::Eight && info.bit_depth != png::BitDepth::Sixteen {
        // Sub-byte depths: the row stride is packed; handle grayscale 1/2/4-bit.
        if info.color_type != png::ColorType::Grayscale {
            return Err(format!(
                "unsupported mask PNG {:?} {:?}",
                info.color_type, info.bit_depth
            ));
        }
        let bits = info.bit_depth as usize;
        let stride = info.line_size;
        let mut out = vec![0u8; w * h];
        for v in 0..h {
            for u in 0..w {
                let bit = u * bits;
                let byte = buf[v * stride + bit / 8];
                let val = (byte >> (8 - bits - bit % 8)) & ((1 << bits) - 1) as u8;
                out[v * w + u] = (val != 0) as u8;
            }
        }
        return Ok((w, h, out));
    }
    let bytes_per_sample = if info.bit_depth == png::BitDepth::Sixteen {
        2
    } else {
        1
    };
    let (channels, colour) = match info.color_type {
        png::ColorType::Grayscale => (1, 1),
        png::ColorType::GrayscaleAlpha => (2, 1),
        png::ColorType::Rgb => (3, 3),
        png::ColorType::Rgba => (4, 3),
        png::ColorType::Indexed => (1, 1),
    };
    let px = channels * bytes_per_sample;
    if buf.len() < w * h * px {
        return Err("PNG data shorter than its size".into());
    }
    let out = buf
        .chunks_exact(px)
        .take(w * h)
        .map(|p| p[..colour * bytes_per_sample].iter().any(|&b| b != 0) as u8)
        .collect();
    Ok((w, h, out))
}
