//! `pve export`: a dataset as a log other robotics tools open, the inverse of `pve import`.
//!
//! - `ros2`: one MCAP file in rosbag2's layout (ros2msg schemas, cdr messages):
//!   `/camera/<camera>/image_raw/compressed` (`sensor_msgs/msg/CompressedImage`, JPEG or PNG) or
//!   `/camera/<camera>/image_raw` (`sensor_msgs/msg/Image`, rgb8), `/action`
//!   (`std_msgs/msg/Float64MultiArray`), `/targets/<name>` and `/reward` (`std_msgs/msg/Float64`),
//!   and for collected datasets `/joint_states` (`sensor_msgs/msg/JointState`: qpos, qvel).
//! - `foxglove`: `/camera/<camera>` as `foxglove.CompressedImage` or `foxglove.RawImage`
//!   (protobuf), and `/action`, `/targets`, `/reward`, `/joint_states` as JSON.
//!
//! Episodes keep the dataset's clock: step t of episode e at `(e * steps + t) * period`.

use std::collections::BTreeMap;
use std::io::BufWriter;
use std::path::Path;

use anyhow::{Context, Result, bail};
use mcap::records::MessageHeader;
use prost::Message;

use crate::data::dataset::Dataset;
use crate::data::episode::Episode;
use crate::data::proto::{descriptor_set, foxglove};

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    Ros2,
    Foxglove,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ImageFormat {
    Jpeg,
    Png,
    Raw,
}

pub struct ExportReport {
    pub messages: u64,
    pub frames: u64,
}

const HEADER_DEFS: &str = "================================================================================\n\
    MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n\
    ================================================================================\n\
    MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n";
const SEP: &str = "================================================================================\n";

/// The `ros2msg` schema text (with the types it uses) of the messages pve writes.
pub(crate) fn ros2_definition(name: &str) -> String {
    match name {
        "sensor_msgs/msg/CompressedImage" => {
            format!("std_msgs/Header header\nstring format\nuint8[] data\n{HEADER_DEFS}")
        }
        "sensor_msgs/msg/Image" => format!(
            "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n{HEADER_DEFS}"
        ),
        "sensor_msgs/msg/JointState" => format!(
            "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n{HEADER_DEFS}"
        ),
        "std_msgs/msg/Float64MultiArray" => format!(
            "std_msgs/MultiArrayLayout layout\nfloat64[] data\n{SEP}MSG: std_msgs/MultiArrayLayout\n\
             MultiArrayDimension[] dim\nuint32 data_offset\n{SEP}MSG: std_msgs/MultiArrayDimension\n\
             string label\nuint32 size\nuint32 stride\n"
        ),
        "std_msgs/msg/Float64" => "float64 data\n".into(),
        other => unreachable!("no definition for {other}"),
    }
}

/// A cdr (little-endian CDR) message being written: fields aligned to their size from the end
/// of the 4-byte encapsulation header.
pub(crate) struct Cdr(pub Vec<u8>);

impl Cdr {
    pub(crate) fn new() -> Cdr {
        Cdr(vec![0, 1, 0, 0])
    }
    pub(crate) fn align(&mut self, n: usize) {
        while !(self.0.len() - 4).is_multiple_of(n) {
            self.0.push(0);
        }
    }
    pub(crate) fn u32(&mut self, v: u32) -> &mut Cdr {
        self.align(4);
        self.0.extend(v.to_le_bytes());
        self
    }
    pub(crate) fn f64(&mut self, v: f64) -> &mut Cdr {
        self.align(8);
        self.0.extend(v.to_le_bytes());
        self
    }
    pub(crate) fn string(&mut self, s: &str) -> &mut Cdr {
        self.u32(s.len() as u32 + 1);
        self.0.extend(s.as_bytes());
        self.0.push(0);
        self
    }
    pub(crate) fn bytes(&mut self, b: &[u8]) -> &mut Cdr {
        self.u32(b.len() as u32);
        self.0.extend(b);
        self
    }
    pub(crate) fn f64s(&mut self, v: &[f64]) -> &mut Cdr {
        self.u32(v.len() as u32);
        for &x in v {
            self.f64(x);
        }
        self
    }
    pub(crate) fn header(&mut self, t: u64, frame: &str) -> &mut Cdr {
        self.align(4);
        self.0.extend(((t / 1_000_000_000) as i32).to_le_bytes());
        self.0.extend(((t % 1_000_000_000) as u32).to_le_bytes());
        self.string(frame)
    }
}

/// RGB pixels as a JPEG (4:2:0, as cameras write them).
pub(crate) fn jpeg(px: &[u8], width: usize, height: usize, quality: i32) -> Result<Vec<u8>> {
    let img = turbojpeg::Image { pixels: px, width, pitch: width * 3, height, format: turbojpeg::PixelFormat::RGB };
    Ok(turbojpeg::compress(img, quality, turbojpeg::Subsamp::Sub2x2).context("JPEG encoding")?.to_vec())
}

fn encode_image(ep: &Episode, t: usize, image: ImageFormat, quality: i32) -> Result<Vec<u8>> {
    let (s, px) = (ep.size, ep.image(t));
    match image {
        ImageFormat::Jpeg => {
            let img =
                turbojpeg::Image { pixels: px, width: s, pitch: s * 3, height: s, format: turbojpeg::PixelFormat::RGB };
            Ok(turbojpeg::compress(img, quality, turbojpeg::Subsamp::Sub2x2).context("JPEG encoding")?.to_vec())
        }
        ImageFormat::Png => {
            let mut out = Vec::new();
            let mut enc = png::Encoder::new(&mut out, s as u32, s as u32);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            enc.write_header()?.write_image_data(px)?;
            Ok(out)
        }
        ImageFormat::Raw => Ok(px.to_vec()),
    }
}

/// Writes the dataset in `data_dir` to the MCAP file `out` (atomically).
pub fn export(data_dir: &Path, out: &Path, format: Format, image: ImageFormat, quality: i32) -> Result<ExportReport> {
    anyhow::ensure!((1..=100).contains(&quality), "--jpeg-quality {quality}: expected 1 to 100");
    let ds = Dataset::open(data_dir)?;
    let task = ds.info.task();
    let (camera, _, steps, _) = ds.info.shape();
    let camera = camera.to_string();
    let (lo, hi) = match (&ds.info.collect, &ds.info.import) {
        (Some(c), _) => c.task.action_bounds(),
        (None, Some(i)) => i.action_bounds,
        (None, None) => bail!("{}: dataset.json has neither collect nor import", data_dir.display()),
    };
    let period_ns = {
        let first = ds.files().first().cloned().context("a dataset without episode files")?;
        crate::data::mcap_file::read_info(&first)?.control_dt_ns()
    };
    let mut report = ExportReport { messages: 0, frames: 0 };
    crate::io::atomic::write_atomically(out, |tmp| {
        let file = std::fs::File::create(tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
        let mut w = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .create(BufWriter::with_capacity(1 << 20, file))?;
        let meta = BTreeMap::from([
            ("targets".to_string(), task.targets.join(",")),
            ("action_bounds".to_string(), format!("{lo},{hi}")),
        ]);
        let none = BTreeMap::new();
        let (image_ch, action_ch, target_chs, reward_ch, joints_ch, json_targets_ch);
        match format {
            Format::Ros2 => {
                let mut schema = |name: &str| w.add_schema(name, "ros2msg", ros2_definition(name).as_bytes());
                let (image_schema, topic) = match image {
                    ImageFormat::Raw => (schema("sensor_msgs/msg/Image")?, format!("/camera/{camera}/image_raw")),
                    _ => (schema("sensor_msgs/msg/CompressedImage")?, format!("/camera/{camera}/image_raw/compressed")),
                };
                let array = schema("std_msgs/msg/Float64MultiArray")?;
                let float = schema("std_msgs/msg/Float64")?;
                let joints = schema("sensor_msgs/msg/JointState")?;
                image_ch = w.add_channel(image_schema, &topic, "cdr", &none)?;
                action_ch = w.add_channel(array, "/action", "cdr", &meta)?;
                target_chs = task
                    .targets
                    .iter()
                    .map(|n| w.add_channel(float, &format!("/targets/{n}"), "cdr", &none))
                    .collect::<Result<Vec<_>, _>>()?;
                reward_ch = w.add_channel(float, "/reward", "cdr", &none)?;
                joints_ch = w.add_channel(joints, "/joint_states", "cdr", &none)?;
                json_targets_ch = 0;
            }
            Format::Foxglove => {
                let topic = format!("/camera/{camera}");
                image_ch = match image {
                    ImageFormat::Raw => {
                        let s =
                            w.add_schema("foxglove.RawImage", "protobuf", &descriptor_set("foxglove/RawImage.proto"))?;
                        w.add_channel(s, &topic, "protobuf", &none)?
                    }
                    _ => {
                        let fds = descriptor_set("foxglove/CompressedImage.proto");
                        let s = w.add_schema("foxglove.CompressedImage", "protobuf", &fds)?;
                        w.add_channel(s, &topic, "protobuf", &none)?
                    }
                };
                action_ch = w.add_channel(0, "/action", "json", &meta)?;
                json_targets_ch = w.add_channel(0, "/targets", "json", &none)?;
                reward_ch = w.add_channel(0, "/reward", "json", &none)?;
                joints_ch = w.add_channel(0, "/joint_states", "json", &none)?;
                target_chs = Vec::new();
            }
        }
        for ep in ds.episodes() {
            let ep = ep?;
            let joint_names: Vec<String> = (0..ep.nq.max(ep.nv)).map(|i| format!("q{i}")).collect();
            for t in 0..ep.steps {
                let time = (ep.id as u64 * steps as u64 + t as u64) * period_ns;
                let mut put = |channel_id: u16, data: &[u8]| -> Result<()> {
                    let h = MessageHeader { channel_id, sequence: t as u32, log_time: time, publish_time: time };
                    w.write_to_known_channel(&h, data)?;
                    report.messages += 1;
                    Ok(())
                };
                let img = encode_image(&ep, t, image, quality)?;
                let fmt = if image == ImageFormat::Png { "png" } else { "jpeg" };
                let s = ep.size as u32;
                let targets = ep.target(t);
                match format {
                    Format::Ros2 => {
                        let mut m = Cdr::new();
                        m.header(time, &camera);
                        if image == ImageFormat::Raw {
                            m.u32(s).u32(s).string("rgb8");
                            m.0.push(0);
                            m.u32(s * 3).bytes(&img);
                        } else {
                            m.string(fmt).bytes(&img);
                        }
                        put(image_ch, &m.0)?;
                        let mut a = Cdr::new();
                        a.u32(0).u32(0).f64s(ep.action(t));
                        put(action_ch, &a.0)?;
                        for (ch, v) in target_chs.iter().zip(targets) {
                            put(*ch, &Cdr::new().f64(*v).0)?;
                        }
                        put(reward_ch, &Cdr::new().f64(ep.rewards[t]).0)?;
                        if ep.nq + ep.nv > 0 {
                            let mut j = Cdr::new();
                            j.header(time, "");
                            j.u32(joint_names.len() as u32);
                            for n in &joint_names {
                                j.string(n);
                            }
                            j.f64s(ep.qpos(t)).f64s(ep.qvel(t)).f64s(&[]);
                            put(joints_ch, &j.0)?;
                        }
                    }
                    Format::Foxglove => {
                        let stamp = Some(prost_types::Timestamp {
                            seconds: (time / 1_000_000_000) as i64,
                            nanos: (time % 1_000_000_000) as i32,
                        });
                        let msg = if image == ImageFormat::Raw {
                            foxglove::RawImage {
                                timestamp: stamp,
                                frame_id: camera.clone(),
                                width: s,
                                height: s,
                                encoding: "rgb8".into(),
                                step: s * 3,
                                data: img,
                                pve_episode: ep.id,
                                pve_step: t as u32,
                            }
                            .encode_to_vec()
                        } else {
                            foxglove::CompressedImage {
                                timestamp: stamp,
                                frame_id: camera.clone(),
                                data: img,
                                format: fmt.into(),
                            }
                            .encode_to_vec()
                        };
                        put(image_ch, &msg)?;
                        put(action_ch, serde_json::json!({ "values": ep.action(t) }).to_string().as_bytes())?;
                        let named: serde_json::Map<String, serde_json::Value> =
                            task.targets.iter().cloned().zip(targets.iter().map(|v| serde_json::json!(v))).collect();
                        put(json_targets_ch, serde_json::Value::Object(named).to_string().as_bytes())?;
                        put(reward_ch, serde_json::json!({ "value": ep.rewards[t] }).to_string().as_bytes())?;
                        if ep.nq + ep.nv > 0 {
                            let j = serde_json::json!({ "name": joint_names, "position": ep.qpos(t), "velocity": ep.qvel(t) });
                            put(joints_ch, j.to_string().as_bytes())?;
                        }
                    }
                }
                report.frames += 1;
            }
        }
        w.finish()?;
        let file = w.into_inner().into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        Ok(())
    })?;
    Ok(report)
}
