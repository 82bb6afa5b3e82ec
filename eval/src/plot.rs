//! The paper's success figure: one bar per method in each task group and in a pooled group,
//! with Wilson 95 % error bars, one colour per method. Written as SVG and as PNG.
//!
//! The figure is a handful of axis-aligned rectangles and labels, so it is laid out once in
//! integer pixels and emitted twice: as SVG text, and rasterised into an RGB buffer encoded
//! with `png`, with labels drawn from the public-domain 8x8 bitmap font of `font8x8`. No
//! system fonts, no font files, identical geometry in both outputs.

use std::path::{Path, PathBuf};

use crate::stats::{Evaluation, Interval};

/// A colour.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rgb(pub u8, pub u8, pub u8);

impl Rgb {
    fn hex(self) -> String {
        format!("#{:02x}{:02x}{:02x}", self.0, self.1, self.2)
    }
}

/// Okabe-Ito colours (distinguishable with colour-blindness), cycled past eight methods.
pub const PALETTE: [Rgb; 8] = [
    Rgb(0xe6, 0x9f, 0x00),
    Rgb(0x56, 0xb4, 0xe9),
    Rgb(0x00, 0x9e, 0x73),
    Rgb(0x00, 0x72, 0xb2),
    Rgb(0xcc, 0x79, 0xa7),
    Rgb(0xd5, 0x5e, 0x00),
    // Yellow late: it is faint on white.
    Rgb(0xf0, 0xe4, 0x42),
    Rgb(0x55, 0x55, 0x55),
];

const WHITE: Rgb = Rgb(255, 255, 255);
const INK: Rgb = Rgb(0x22, 0x22, 0x22);
const GRID: Rgb = Rgb(0xdd, 0xdd, 0xdd);

/// Horizontal placement of a label relative to its x.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Anchor {
    Start,
    Middle,
    End,
}

#[derive(Debug, Clone)]
enum Shape {
    /// Filled rectangle (lines are 1-2 px rectangles).
    Rect { x: i32, y: i32, w: i32, h: i32, fill: Rgb },
    /// A label; `y` is the top of its 8 * scale px box. Vertical labels read upwards, `x`
    /// their left edge and `y` their centre.
    Text { x: i32, y: i32, text: String, scale: i32, anchor: Anchor, vertical: bool },
}

/// One bar as drawn, for tests and callers.
#[derive(Debug, Clone)]
pub struct Bar {
    /// Method.
    pub method: String,
    /// Task name, or `pooled`.
    pub group: String,
    /// Success rate.
    pub rate: f64,
    /// Its Wilson interval.
    pub wilson: Interval,
    /// Left edge, px.
    pub x: i32,
    /// Top edge, px.
    pub y: i32,
    /// Width, px.
    pub w: i32,
    /// Height, px (rate x plot height).
    pub h: i32,
    /// Fill.
    pub fill: Rgb,
}

/// A laid-out figure.
#[derive(Debug, Clone)]
pub struct Figure {
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
    /// Top of the plot area (rate 1), px.
    pub plot_top: i32,
    /// Height of the plot area (rate 0 to 1), px.
    pub plot_height: i32,
    /// The bars.
    pub bars: Vec<Bar>,
    shapes: Vec<Shape>,
}

/// Why a plot could not be written.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// A file or folder could not be written.
    #[error("cannot write {path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// PNG encoding failed.
    #[error("cannot encode the PNG: {0}")]
    Png(#[from] png::EncodingError),
}

const LEFT: i32 = 96;
const RIGHT: i32 = 24;
const PLOT_TOP: i32 = 96;
const PLOT_HEIGHT: i32 = 400;
const BAR_W: i32 = 26;
const BAR_GAP: i32 = 4;
const GROUP_PAD: i32 = 40;
const POOL_GAP: i32 = 24;
const GLYPH: i32 = 8;

const TITLE: &str = "Success (s_j >= 3), two-sided 95 % Wilson";

fn text_width(text: &str, scale: i32) -> i32 {
    text.chars().count() as i32 * GLYPH * scale
}

/// A legend entry's width: its swatch, its name and the gap after it.
fn legend_step(method: &str) -> i32 {
    22 + text_width(method, 2) + 28
}

/// Lays out the success figure of an evaluation.
pub fn figure(eval: &Evaluation) -> Figure {
    let methods = eval.methods.len().max(1) as i32;
    let groups = eval.tasks.len() as i32 + 1;
    // Wide enough for the title and the legend's one line, the groups sharing what is added.
    let legend_w: i32 = eval.methods.iter().map(|m| legend_step(&m.method)).sum();
    let header_w = text_width(TITLE, 2).max(legend_w);
    let group_w = (methods * (BAR_W + BAR_GAP) - BAR_GAP + GROUP_PAD).max(180).max((header_w - POOL_GAP + groups - 1) / groups);
    let width = LEFT + groups * group_w + POOL_GAP + RIGHT;
    let plot_bottom = PLOT_TOP + PLOT_HEIGHT;
    let height = plot_bottom + 76;
    let y_of = |rate: f64| plot_bottom - (rate.clamp(0.0, 1.0) * f64::from(PLOT_HEIGHT)).round() as i32;
    let mut shapes = Vec::new();
    let text = |x: i32, y: i32, t: &str, scale: i32, anchor: Anchor, vertical: bool| Shape::Text {
        x,
        y,
        text: t.to_owned(),
        scale,
        anchor,
        vertical,
    };

    shapes.push(Shape::Rect { x: 0, y: 0, w: width, h: height, fill: WHITE });
    shapes.push(text(LEFT, 16, TITLE, 2, Anchor::Start, false));
    // Legend: one swatch per method.
    let mut lx = LEFT;
    for (i, m) in eval.methods.iter().enumerate() {
        shapes.push(Shape::Rect { x: lx, y: 48, w: 16, h: 16, fill: PALETTE[i % PALETTE.len()] });
        shapes.push(text(lx + 22, 48, &m.method, 2, Anchor::Start, false));
        lx += legend_step(&m.method);
    }
    // Grid and y axis.
    let plot_right = width - RIGHT;
    for tick in (0..=100).step_by(20) {
        let y = y_of(f64::from(tick) / 100.0);
        shapes.push(Shape::Rect { x: LEFT, y, w: plot_right - LEFT, h: 1, fill: GRID });
        shapes.push(text(LEFT - 10, y - GLYPH, &tick.to_string(), 2, Anchor::End, false));
    }
    shapes.push(text(16, PLOT_TOP + PLOT_HEIGHT / 2, "success rate (%)", 2, Anchor::Middle, true));

    let mut bars = Vec::new();
    let mut group_x = LEFT;
    for g in 0..groups {
        let pooled = g == groups - 1;
        if pooled {
            group_x += POOL_GAP;
            shapes.push(Shape::Rect { x: group_x - POOL_GAP / 2, y: PLOT_TOP, w: 1, h: PLOT_HEIGHT, fill: INK });
        }
        let (name, sub) = if pooled {
            let mut ns: Vec<u32> = eval.methods.iter().map(|m| m.pooled.n).collect();
            ns.sort_unstable();
            ns.dedup();
            ("pooled".to_owned(), if ns.len() == 1 { format!("all, n={}", ns[0]) } else { "all tasks".to_owned() })
        } else {
            let t = &eval.tasks[g as usize];
            let mut ns: Vec<u32> = eval.methods.iter().filter_map(|m| m.cell(&t.task)).map(|c| c.n).collect();
            ns.sort_unstable();
            ns.dedup();
            (t.task.clone(), if ns.len() == 1 { format!("{}, n={}", t.split, ns[0]) } else { t.split.to_string() })
        };
        let centre = group_x + group_w / 2;
        for (line, label) in [&name, &sub].into_iter().enumerate() {
            let scale = if text_width(label, 2) <= group_w - 8 { 2 } else { 1 };
            shapes.push(text(centre, plot_bottom + 12 + line as i32 * 24, label, scale, Anchor::Middle, false));
        }
        let first = centre - (methods * (BAR_W + BAR_GAP) - BAR_GAP) / 2;
        for (i, m) in eval.methods.iter().enumerate() {
            let (rate, wilson) = if pooled {
                (m.pooled.rate, m.pooled.wilson)
            } else {
                match m.cell(&eval.tasks[g as usize].task) {
                    Some(c) => (c.rate, c.wilson),
                    None => continue,
                }
            };
            let x = first + i as i32 * (BAR_W + BAR_GAP);
            let y = y_of(rate);
            let fill = PALETTE[i % PALETTE.len()];
            shapes.push(Shape::Rect { x, y, w: BAR_W, h: plot_bottom - y, fill });
            // Error bar: a 2 px stem from the lower to the upper bound, 12 px caps.
            let (lo, hi) = (y_of(wilson.lo), y_of(wilson.hi));
            let cx = x + BAR_W / 2;
            shapes.push(Shape::Rect { x: cx - 1, y: hi, w: 2, h: (lo - hi).max(1), fill: INK });
            shapes.push(Shape::Rect { x: cx - 6, y: hi - 1, w: 12, h: 2, fill: INK });
            shapes.push(Shape::Rect { x: cx - 6, y: lo - 1, w: 12, h: 2, fill: INK });
            bars.push(Bar { method: m.method.clone(), group: name.clone(), rate, wilson, x, y, w: BAR_W, h: plot_bottom - y, fill });
        }
        group_x += group_w;
    }
    // Axes last, over the bars' feet.
    shapes.push(Shape::Rect { x: LEFT - 2, y: PLOT_TOP, w: 2, h: PLOT_HEIGHT + 2, fill: INK });
    shapes.push(Shape::Rect { x: LEFT - 2, y: plot_bottom, w: plot_right - LEFT + 2, h: 2, fill: INK });

    Figure { width: width as u32, height: height as u32, plot_top: PLOT_TOP, plot_height: PLOT_HEIGHT, bars, shapes }
}

fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

impl Figure {
    /// The figure as an SVG document.
    pub fn svg(&self) -> String {
        let mut out = format!(
            "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" viewBox=\"0 0 {w} {h}\" \
             font-family=\"DejaVu Sans, Helvetica, Arial, sans-serif\">\n",
            w = self.width,
            h = self.height
        );
        for s in &self.shapes {
            match s {
                Shape::Rect { x, y, w, h, fill } => {
                    out.push_str(&format!("<rect x=\"{x}\" y=\"{y}\" width=\"{w}\" height=\"{h}\" fill=\"{}\"/>\n", fill.hex()));
                }
                Shape::Text { x, y, text, scale, anchor, vertical } => {
                    let size = 7 * scale + 1;
                    let anchor = match anchor {
                        Anchor::Start => "start",
                        Anchor::Middle => "middle",
                        Anchor::End => "end",
                    };
                    let t = xml_escape(text);
                    if *vertical {
                        // Baseline on the right edge of the box, reading upwards.
                        let bx = x + GLYPH * scale - 2;
                        out.push_str(&format!(
                            "<text x=\"{bx}\" y=\"{y}\" font-size=\"{size}\" text-anchor=\"{anchor}\" fill=\"{}\" \
                             transform=\"rotate(-90 {bx} {y})\">{t}</text>\n",
                            INK.hex()
                        ));
                    } else {
                        let baseline = y + GLYPH * scale - scale;
                        out.push_str(&format!(
                            "<text x=\"{x}\" y=\"{baseline}\" font-size=\"{size}\" text-anchor=\"{anchor}\" fill=\"{}\">{t}</text>\n",
                            INK.hex()
                        ));
                    }
                }
            }
        }
        for b in &self.bars {
            // Machine-readable values next to the drawing.
            out.push_str(&format!(
                "<!-- bar method=\"{}\" group=\"{}\" rate=\"{:.6}\" lo=\"{:.6}\" hi=\"{:.6}\" -->\n",
                xml_escape(&b.method),
                xml_escape(&b.group),
                b.rate,
                b.wilson.lo,
                b.wilson.hi
            ));
        }
        out.push_str("</svg>\n");
        out
    }

    /// The figure rasterised as RGB, row-major, 3 bytes per pixel.
    pub fn rgb(&self) -> Vec<u8> {
        let (w, h) = (self.width as i32, self.height as i32);
        let mut buf = vec![255u8; (w * h * 3) as usize];
        let mut put = |x: i32, y: i32, c: Rgb| {
            if (0..w).contains(&x) && (0..h).contains(&y) {
                let i = ((y * w + x) * 3) as usize;
                buf[i..i + 3].copy_from_slice(&[c.0, c.1, c.2]);
            }
        };
        for s in &self.shapes {
            match s {
                Shape::Rect { x, y, w: rw, h: rh, fill } => {
                    for py in *y..y + rh {
                        for px in *x..x + rw {
                            put(px, py, *fill);
                        }
                    }
                }
                Shape::Text { x, y, text, scale, anchor, vertical } => {
                    let len = text_width(text, *scale);
                    let start = match anchor {
                        Anchor::Start => 0,
                        Anchor::Middle => len / 2,
                        Anchor::End => len,
                    };
                    for (ci, ch) in text.chars().enumerate() {
                        let glyph =
                            font8x8::legacy::BASIC_LEGACY.get(ch as usize).copied().unwrap_or(font8x8::legacy::BASIC_LEGACY[b'?' as usize]);
                        for (gy, row) in glyph.iter().enumerate() {
                            for gx in 0..8 {
                                if row >> gx & 1 == 0 {
                                    continue;
                                }
                                // Position along the text, then across it.
                                let along = ci as i32 * GLYPH * scale + gx * scale - start;
                                let across = gy as i32 * scale;
                                for sy in 0..*scale {
                                    for sx in 0..*scale {
                                        if *vertical {
                                            put(x + across + sy, y - along - sx, INK);
                                        } else {
                                            put(x + along + sx, y + across + sy, INK);
                                        }
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
        buf
    }

    /// The figure as a PNG file's bytes.
    pub fn png(&self) -> Result<Vec<u8>, PlotError> {
        let mut bytes = Vec::new();
        let mut encoder = png::Encoder::new(&mut bytes, self.width, self.height);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder.write_header()?;
        writer.write_image_data(&self.rgb())?;
        writer.finish()?;
        Ok(bytes)
    }
}

/// Writes `PREFIX.png` and `PREFIX.svg` (creating PREFIX's folder) and returns their paths.
pub fn write(eval: &Evaluation, prefix: &Path) -> Result<(PathBuf, PathBuf), PlotError> {
    let fig = figure(eval);
    let with_ext = |ext: &str| {
        let mut s = prefix.as_os_str().to_owned();
        s.push(".");
        s.push(ext);
        PathBuf::from(s)
    };
    let (png_path, svg_path) = (with_ext("png"), with_ext("svg"));
    if let Some(dir) = prefix.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| PlotError::Io { path: dir.to_owned(), source })?;
    }
    let png = fig.png()?;
    std::fs::write(&png_path, png).map_err(|source| PlotError::Io { path: png_path.clone(), source })?;
    std::fs::write(&svg_path, fig.svg()).map_err(|source| PlotError::Io { path: svg_path.clone(), source })?;
    Ok((png_path, svg_path))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two tasks of five short-named methods gave a figure narrower than its
    /// title (the title was cut at "Wil"); every label's box now fits.
    #[test]
    fn the_title_and_legend_fit_however_few_the_groups() {
        let rows: Vec<crate::Rollout> = ["M3", "M5", "M6", "random", "scripted"]
            .iter()
            .flat_map(|m| {
                [("rice ball", crate::Split::Id), ("held-out rice ball", crate::Split::Ood)].map(|(task, split)| crate::Rollout {
                    id: format!("{m}/{task}"),
                    method: (*m).to_owned(),
                    task: task.to_owned(),
                    split,
                    human: [3; 5],
                    vlm: [3; 3],
                    line: 2,
                })
            })
            .collect();
        let fig = figure(&crate::evaluate(&rows));
        for shape in &fig.shapes {
            if let Shape::Text { x, text, scale, anchor: Anchor::Start, vertical: false, .. } = shape {
                let right = x + text_width(text, *scale);
                assert!(right <= fig.width as i32, "{text:?} ends at {right} px of {}", fig.width);
            }
        }
    }
}
