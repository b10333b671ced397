//! Camera messages to training frames: decode (raw pixels, JPEG, PNG), crop, and resize with
//! an area filter (each output pixel is the mean of the input area it covers) to `size` x
//! `size` RGB. JPEG is decoded at the smallest DCT scale (1/8, 1/4, 1/2) that keeps the crop
//! at least `size` pixels wide and high (unless `jpeg_scaling` is off), so a 640 x 480 frame
//! for 64 px training never goes through a full-size inverse DCT.

use std::borrow::Cow;

use anyhow::{Context, Result, bail, ensure};

use super::codec::Decoded;
use super::path::FieldPath;

/// The image message types pve reads, by schema name.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ImageKind {
    /// `foxglove.RawImage`, `sensor_msgs/msg/Image`: width, height, encoding, step, data.
    Raw,
    /// `foxglove.CompressedImage`, `sensor_msgs/msg/CompressedImage`: format, data.
    Compressed,
}

impl ImageKind {
    pub fn of_schema(name: &str) -> Result<ImageKind> {
        match name.replace("/msg/", "/").as_str() {
            "foxglove.RawImage" | "sensor_msgs/Image" => Ok(ImageKind::Raw),
            "foxglove.CompressedImage" | "sensor_msgs/CompressedImage" => Ok(ImageKind::Compressed),
            other => bail!(
                "schema '{other}' is not an image: expected foxglove.RawImage, foxglove.CompressedImage, \
                 sensor_msgs/msg/Image or sensor_msgs/msg/CompressedImage"
            ),
        }
    }
}

/// The crop of the input frame, in input pixels: x, y, width, height.
pub type Crop = [u32; 4];

/// The square crop centred in a `w` x `h` frame.
pub fn centred_square(w: u32, h: u32) -> Crop {
    let s = w.min(h);
    [(w - s) / 2, (h - s) / 2, s, s]
}

/// One camera message as a `size` x `size` RGB frame, written into `out`.
pub fn frame(
    kind: ImageKind,
    msg: &Decoded,
    crop: Option<Crop>,
    size: usize,
    jpeg_scaling: bool,
    out: &mut [u8],
) -> Result<()> {
    let data = msg.bytes(&FieldPath::field("data"))?;
    match kind {
        ImageKind::Raw => {
            let num = |f: &str| msg.num(&FieldPath::field(f)).map(|v| v as usize);
            let (w, h, step) = (num("width")?, num("height")?, num("step")?);
            let encoding = msg.get(&FieldPath::field("encoding"))?.text(&FieldPath::field("encoding"))?;
            let rgb = raw_to_rgb(&data, w, h, step, &encoding)?;
            let crop = crop_in(crop, w as u32, h as u32)?;
            resize_area(&rgb, w, [crop[0] as f64, crop[1] as f64, crop[2] as f64, crop[3] as f64], size, out);
            Ok(())
        }
        ImageKind::Compressed => compressed(&data, crop, size, jpeg_scaling, out),
    }
}

fn crop_in(crop: Option<Crop>, w: u32, h: u32) -> Result<Crop> {
    let c = crop.unwrap_or_else(|| centred_square(w, h));
    ensure!(
        c[2] > 0 && c[3] > 0 && c[0] + c[2] <= w && c[1] + c[3] <= h,
        "crop [{}, {}, {}, {}] does not fit in a {w} x {h} frame",
        c[0],
        c[1],
        c[2],
        c[3]
    );
    Ok(c)
}

/// Raw pixels (`rgb8`, `bgr8`, `rgba8`, `bgra8`, `mono8`) as tightly packed RGB (tightly
/// packed `rgb8` as it is, without a copy).
fn raw_to_rgb<'a>(data: &'a [u8], w: usize, h: usize, step: usize, encoding: &str) -> Result<Cow<'a, [u8]>> {
    let channels = match encoding {
        "rgb8" | "bgr8" => 3,
        "rgba8" | "bgra8" => 4,
        "mono8" | "8UC1" => 1,
        other => bail!("pixel format '{other}' is not supported: expected rgb8, bgr8, rgba8, bgra8 or mono8"),
    };
    ensure!(w > 0 && h > 0, "image of {w} x {h} pixels");
    ensure!(step >= w * channels, "step {step} is less than width {w} x {channels} bytes");
    ensure!(data.len() >= step * (h - 1) + w * channels, "{encoding} image of {w} x {h}: {} bytes of data", data.len());
    if encoding == "rgb8" && step == w * 3 {
        return Ok(Cow::Borrowed(&data[..w * h * 3]));
    }
    let mut rgb = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        let row = &data[y * step..y * step + w * channels];
        match encoding {
            "rgb8" => rgb.extend_from_slice(row),
            "bgr8" => rgb.extend(row.chunks_exact(3).flat_map(|p| [p[2], p[1], p[0]])),
            "rgba8" => rgb.extend(row.chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]])),
            "bgra8" => rgb.extend(row.chunks_exact(4).flat_map(|p| [p[2], p[1], p[0]])),
            _ => rgb.extend(row.iter().flat_map(|&v| [v, v, v])),
        }
    }
    Ok(Cow::Owned(rgb))
}

/// JPEG or PNG, told apart by their signatures (the `format` strings in the wild vary).
pub fn compressed(data: &[u8], crop: Option<Crop>, size: usize, jpeg_scaling: bool, out: &mut [u8]) -> Result<()> {
    if data.starts_with(&[0xFF, 0xD8]) {
        jpeg(data, crop, size, jpeg_scaling, out)
    } else if data.starts_with(b"\x89PNG") {
        let mut dec = png::Decoder::new(std::io::Cursor::new(data));
        dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
        let mut reader = dec.read_info().context("corrupt PNG header")?;
        let mut buf = vec![0; reader.output_buffer_size().context("PNG too large")?];
        let info = reader.next_frame(&mut buf).context("corrupt PNG data")?;
        let (w, h) = (info.width as usize, info.height as usize);
        let encoding = match info.color_type {
            png::ColorType::Rgb => "rgb8",
            png::ColorType::Rgba => "rgba8",
            png::ColorType::Grayscale => "mono8",
            other => bail!("PNG colour type {other:?} is not supported"),
        };
        let rgb = raw_to_rgb(&buf, w, h, info.line_size, encoding)?;
        let c = crop_in(crop, w as u32, h as u32)?;
        resize_area(&rgb, w, [c[0] as f64, c[1] as f64, c[2] as f64, c[3] as f64], size, out);
        Ok(())
    } else {
        bail!("compressed image data is neither JPEG nor PNG (first bytes {:02x?})", &data[..data.len().min(4)])
    }
}

thread_local! {
    /// One libjpeg-turbo decompressor per thread, reused for every frame.
    static DECOMPRESSOR: std::cell::RefCell<Option<turbojpeg::Decompressor>> = const { std::cell::RefCell::new(None) };
}

fn jpeg(data: &[u8], crop: Option<Crop>, size: usize, jpeg_scaling: bool, out: &mut [u8]) -> Result<()> {
    DECOMPRESSOR.with(|cell| {
        let mut slot = cell.borrow_mut();
        if slot.is_none() {
            *slot = Some(turbojpeg::Decompressor::new().context("cannot start the JPEG decoder")?);
        }
        let dec = slot.as_mut().expect("set above");
        let header = dec.read_header(data).context("corrupt JPEG header")?;
        let (w, h) = (header.width, header.height);
        let c = crop_in(crop, w as u32, h as u32)?;
        // The largest reduction that keeps the crop at least `size` pixels in both axes.
        let mut scale = 1;
        while jpeg_scaling
            && scale < 8
            && (c[2] / (scale * 2)) as usize >= size
            && (c[3] / (scale * 2)) as usize >= size
        {
            scale *= 2;
        }
        // Asked for this size, libjpeg-turbo decodes at the DCT scale 1/scale.
        let (sw, sh) = (w.div_ceil(scale as usize), h.div_ceil(scale as usize));
        let mut rgb = vec![0u8; sw * sh * 3];
        let image = turbojpeg::Image {
            pixels: &mut rgb[..],
            width: sw,
            pitch: sw * 3,
            height: sh,
            format: turbojpeg::PixelFormat::RGB,
        };
        dec.decompress(data, image).context("corrupt JPEG data")?;
        let (f, g) = (sw as f64 / w as f64, sh as f64 / h as f64);
        resize_area(&rgb, sw, [c[0] as f64 * f, c[1] as f64 * g, c[2] as f64 * f, c[3] as f64 * g], size, out);
        Ok(())
    })
}

/// For each output pixel along one axis: the input pixels it covers and their weights (the
/// covered length over the output pixel's length).
fn area_taps(start: f64, len: f64, n_in: usize, n_out: usize) -> Vec<Vec<(usize, f32)>> {
    let step = len / n_out as f64;
    (0..n_out)
        .map(|i| {
            let (a, b) = (start + i as f64 * step, start + (i + 1) as f64 * step);
            let mut taps = Vec::new();
            let mut x = a.floor() as usize;
            while (x as f64) < b && x < n_in {
                let cover = (b.min(x as f64 + 1.0) - a.max(x as f64)).max(0.0);
                if cover > 0.0 {
                    taps.push((x, (cover / step) as f32));
                }
                x += 1;
            }
            taps
        })
        .collect()
}

/// Area-filter resize of the rectangle `rect` (x, y, w, h; fractional) of an RGB image that is
/// `width` pixels wide into a `size` x `size` RGB frame.
pub fn resize_area(rgb: &[u8], width: usize, rect: [f64; 4], size: usize, out: &mut [u8]) {
    let height = rgb.len() / (width * 3);
    let xs = area_taps(rect[0], rect[2], width, size);
    let ys = area_taps(rect[1], rect[3], height, size);
    let (y0, y1) = (ys[0][0].0, ys[size - 1].last().map_or(0, |t| t.0) + 1);
    // Horizontal pass over the rows the vertical taps use.
    let mut rows = vec![0f32; (y1 - y0) * size * 3];
    for y in y0..y1 {
        let src = &rgb[y * width * 3..(y + 1) * width * 3];
        let dst = &mut rows[(y - y0) * size * 3..(y - y0 + 1) * size * 3];
        for (o, taps) in xs.iter().enumerate() {
            let mut acc = [0f32; 3];
            for &(x, w) in taps {
                for c in 0..3 {
                    acc[c] += w * src[x * 3 + c] as f32;
                }
            }
            dst[o * 3..o * 3 + 3].copy_from_slice(&acc);
        }
    }
    for (o, taps) in ys.iter().enumerate() {
        for i in 0..size * 3 {
            let v: f32 = taps.iter().map(|&(y, w)| w * rows[(y - y0) * size * 3 + i]).sum();
            out[o * size * 3 + i] = v.round().clamp(0.0, 255.0) as u8;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn area_resize_averages_blocks_and_keeps_size() {
        // 4 x 4 -> 2 x 2: each output pixel is the mean of a 2 x 2 block.
        let rgb: Vec<u8> = (0..16u8).flat_map(|i| [i * 10, 0, 255]).collect();
        let mut out = vec![0; 2 * 2 * 3];
        resize_area(&rgb, 4, [0.0, 0.0, 4.0, 4.0], 2, &mut out);
        let mean =
            |a: u8, b: u8, c: u8, d: u8| ((a as f32 + b as f32 + c as f32 + d as f32) * 10.0 / 4.0).round() as u8;
        assert_eq!(out[0], mean(0, 1, 4, 5));
        assert_eq!(out[3], mean(2, 3, 6, 7));
        assert_eq!(out[6], mean(8, 9, 12, 13));
        assert_eq!((out[1], out[2]), (0, 255));
        // Same size: the identity.
        let mut same = vec![0; rgb.len()];
        resize_area(&rgb, 4, [0.0, 0.0, 4.0, 4.0], 4, &mut same);
        assert_eq!(same, rgb);
        // 3 -> 2 on a constant image stays constant (fractional coverage sums to one).
        let flat = vec![77u8; 3 * 3 * 3];
        let mut o = vec![0; 2 * 2 * 3];
        resize_area(&flat, 3, [0.0, 0.0, 3.0, 3.0], 2, &mut o);
        assert!(o.iter().all(|&v| v == 77), "{o:?}");
    }

    #[test]
    fn raw_encodings() {
        let px = [1u8, 2, 3, 4];
        assert_eq!(&*raw_to_rgb(&px, 1, 1, 4, "bgra8").unwrap(), [3, 2, 1]);
        assert_eq!(&*raw_to_rgb(&px[..1], 1, 1, 1, "mono8").unwrap(), [1, 1, 1]);
        let e = raw_to_rgb(&px, 1, 1, 4, "yuv422").unwrap_err().to_string();
        assert!(e.contains("'yuv422' is not supported"), "{e}");
        assert!(raw_to_rgb(&px, 2, 2, 6, "rgb8").is_err());
    }
}
