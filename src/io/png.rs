//! PNG images, written atomically.

use std::path::Path;

use anyhow::Result;

/// Writes an RGB image as PNG, atomically (temp name, then rename).
pub fn write_png(path: &Path, w: usize, h: usize, rgb: &[u8]) -> Result<()> {
    crate::io::atomic::write_atomically(path, |tmp| {
        let file = std::fs::File::create(tmp)?;
        let mut enc = png::Encoder::new(std::io::BufWriter::new(file), w as u32, h as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.write_header()?.write_image_data(rgb)?;
        Ok(())
    })
}
