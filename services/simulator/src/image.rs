//! Pictures for people: the egocentric frame as PNG, and a labelled top-down map of a
//! scene as SVG or PNG (PNG labels use an 8×8 bitmap font).

use std::fmt::Write as _;
use std::path::Path;

use domain::{Category, Pose};

use crate::scene::SceneSpec;

/// Encodes RGB bytes as a PNG.
pub fn png_bytes(width: u32, height: u32, rgb: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, width, height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().expect("png header to memory");
        w.write_image_data(rgb).expect("png data to memory");
    }
    out
}

/// Writes RGB bytes to a PNG file.
pub fn write_png(path: &Path, width: u32, height: u32, rgb: &[u8]) -> std::io::Result<()> {
    std::fs::write(path, png_bytes(width, height, rgb))
}

const PX_PER_M: f32 = 90.0;
const MARGIN: f32 = 30.0;

struct MapGeom {
    w: u32,
    h: u32,
    x0: f32,
    z1: f32,
}

impl MapGeom {
    fn new(spec: &SceneSpec) -> MapGeom {
        let b = spec.bounds;
        MapGeom {
            w: (b.width() * PX_PER_M + 2.0 * MARGIN) as u32,
            h: (b.depth() * PX_PER_M + 2.0 * MARGIN) as u32,
            x0: b.x0,
            z1: b.z1,
        }
    }
    /// Map pixel of a floor point; +z points up on the map.
    fn px(&self, x: f32, z: f32) -> (f32, f32) {
        (MARGIN + (x - self.x0) * PX_PER_M, MARGIN + (self.z1 - z) * PX_PER_M)
    }
}

/// Objects in drawing order: structure first, then by top height so small items lie on top.
fn draw_order(spec: &SceneSpec) -> Vec<usize> {
    let mut order: Vec<usize> = (0..spec.objects.len()).filter(|&i| spec.objects[i].category != Category::Ceiling).collect();
    order.sort_by(|&a, &b| {
        let (oa, ob) = (&spec.objects[a], &spec.objects[b]);
        let ka = (oa.category != Category::Floor, oa.bounds().1[1]);
        let kb = (ob.category != Category::Floor, ob.bounds().1[1]);
        ka.0.cmp(&kb.0).then(ka.1.total_cmp(&kb.1))
    });
    order
}

fn labelled(c: Category) -> bool {
    !c.is_structure() && !matches!(c, Category::Cabinet | Category::CounterTop | Category::Painting)
}

/// Objects to label: one label per category within 0.6 m (four burners get one).
fn labels(spec: &SceneSpec) -> Vec<&crate::scene::Object> {
    let mut out: Vec<&crate::scene::Object> = Vec::new();
    for o in spec.objects.iter().filter(|o| labelled(o.category)) {
        let c = o.centroid();
        let near = out.iter().any(|p| {
            let q = p.centroid();
            p.category == o.category && (q[0] - c[0]).hypot(q[2] - c[2]) < 0.6
        });
        if !near {
            out.push(o);
        }
    }
    out
}

/// An SVG top-down map with rooms, furniture and labelled objects, and optional poses.
pub fn map_svg(spec: &SceneSpec, path: &[Pose]) -> String {
    map_svg_marked(spec, path, &[])
}

/// [`map_svg`] with numbered marks (planned waypoints: floor position and label) on top.
pub fn map_svg_marked(spec: &SceneSpec, path: &[Pose], marks: &[([f32; 3], String)]) -> String {
    let g = MapGeom::new(spec);
    let mut s = String::new();
    let _ = writeln!(s, r#"<svg xmlns="http://www.w3.org/2000/svg" width="{}" height="{}" viewBox="0 0 {} {}" font-family="sans-serif">"#, g.w, g.h, g.w, g.h);
    let _ = writeln!(s, r##"<rect width="100%" height="100%" fill="#fafafa"/>"##);
    let _ = writeln!(s, r#"<title>{}</title>"#, spec.name);
    for &i in &draw_order(spec) {
        let o = &spec.objects[i];
        let (lo, hi) = o.bounds();
        let (ax, ay) = g.px(lo[0], hi[2]);
        let (bx, by) = g.px(hi[0], lo[2]);
        let [r, gg, b] = o.color;
        let stroke = if o.category == Category::Floor { "none" } else { "#333" };
        let _ = writeln!(
            s,
            r#"<rect x="{ax:.1}" y="{ay:.1}" width="{:.1}" height="{:.1}" fill="rgb({r},{gg},{b})" stroke="{stroke}" stroke-width="0.6"><title>{} #{}</title></rect>"#,
            (bx - ax).max(1.0),
            (by - ay).max(1.0),
            o.category,
            o.id
        );
    }
    for room in &spec.rooms {
        let (cx, cz) = room.rect.center();
        let (x, y) = g.px(cx, cz);
        let _ = writeln!(s, r##"<text x="{x:.1}" y="{y:.1}" font-size="16" fill="#0006" text-anchor="middle">{}</text>"##, room.room_type);
    }
    for o in labels(spec) {
        let c = o.centroid();
        let (x, y) = g.px(c[0], c[2]);
        let _ = writeln!(s, r##"<text x="{x:.1}" y="{:.1}" font-size="9" text-anchor="middle" fill="#000" stroke="#fff" stroke-width="2" paint-order="stroke">{}</text>"##, y + 3.0, o.category);
    }
    if !path.is_empty() {
        let pts: Vec<String> = path.iter().map(|p| { let (x, y) = g.px(p.x, p.z); format!("{x:.1},{y:.1}") }).collect();
        let _ = writeln!(s, r##"<polyline points="{}" fill="none" stroke="#d22" stroke-width="2"/>"##, pts.join(" "));
        let last = path.last().expect("non-empty");
        let (x, y) = g.px(last.x, last.z);
        let (sy, cy) = (last.yaw as f32).to_radians().sin_cos();
        let _ = writeln!(s, r##"<circle cx="{x:.1}" cy="{y:.1}" r="{:.1}" fill="#d22"/><line x1="{x:.1}" y1="{y:.1}" x2="{:.1}" y2="{:.1}" stroke="#d22" stroke-width="3"/>"##, 0.2 * PX_PER_M, x + sy * 30.0, y - cy * 30.0);
    }
    for (k, (p, label)) in marks.iter().enumerate() {
        let (x, y) = g.px(p[0], p[2]);
        let label = label.replace('&', "&amp;").replace('<', "&lt;");
        let _ = writeln!(
            s,
            r##"<g class="waypoint"><circle cx="{x:.1}" cy="{y:.1}" r="7" fill="#1565c0" stroke="#fff" stroke-width="1.5"><title>{label}</title></circle><text x="{x:.1}" y="{:.1}" font-size="9" fill="#fff" text-anchor="middle">{}</text></g>"##,
            y + 3.0,
            k + 1
        );
    }
    s.push_str("</svg>\n");
    s
}

/// A PNG top-down map: the same drawing as [`map_svg`], rasterised with bitmap labels.
pub fn map_png(spec: &SceneSpec, path: &[Pose]) -> Vec<u8> {
    let g = MapGeom::new(spec);
    let (w, h) = (g.w as i32, g.h as i32);
    let mut img = vec![250u8; (w * h * 3) as usize];
    let fill = |img: &mut Vec<u8>, x0: i32, y0: i32, x1: i32, y1: i32, c: [u8; 3]| {
        for y in y0.max(0)..y1.min(h) {
            for x in x0.max(0)..x1.min(w) {
                let k = ((y * w + x) * 3) as usize;
                img[k..k + 3].copy_from_slice(&c);
            }
        }
    };
    for &i in &draw_order(spec) {
        let o = &spec.objects[i];
        let (lo, hi) = o.bounds();
        let (ax, ay) = g.px(lo[0], hi[2]);
        let (bx, by) = g.px(hi[0], lo[2]);
        let (ax, ay, bx, by) = (ax as i32, ay as i32, (bx as i32).max(ax as i32 + 1), (by as i32).max(ay as i32 + 1));
        if o.category != Category::Floor {
            fill(&mut img, ax, ay, bx, by, [50, 50, 50]);
            fill(&mut img, ax + 1, ay + 1, bx - 1, by - 1, o.color);
        } else {
            fill(&mut img, ax, ay, bx, by, o.color);
        }
    }
    for (k, p) in path.iter().enumerate() {
        let (x, y) = g.px(p.x, p.z);
        let r = if k + 1 == path.len() { 7 } else { 2 };
        fill(&mut img, x as i32 - r, y as i32 - r, x as i32 + r, y as i32 + r, [220, 30, 30]);
    }
    for o in labels(spec) {
        let c = o.centroid();
        let (x, y) = g.px(c[0], c[2]);
        let text = o.category.name();
        draw_text(&mut img, w, h, x as i32 - 4 * text.len() as i32, y as i32 - 4, text);
    }
    png_bytes(g.w, g.h, &img)
}

fn draw_text(img: &mut [u8], w: i32, h: i32, x0: i32, y0: i32, text: &str) {
    use font8x8::UnicodeFonts;
    for (n, ch) in text.chars().enumerate() {
        let Some(glyph) = font8x8::BASIC_FONTS.get(ch) else { continue };
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..8 {
                let (x, y) = (x0 + n as i32 * 8 + col, y0 + row as i32);
                if x < 0 || y < 0 || x >= w || y >= h {
                    continue;
                }
                let k = ((y * w + x) * 3) as usize;
                let on = bits & (1 << col) != 0;
                if on {
                    img[k..k + 3].copy_from_slice(&[0, 0, 0]);
                }
            }
        }
    }
}
