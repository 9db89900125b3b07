//! Qualitative figures: contact sheets (SVG with embedded JPEG frames) of decision steps, each row
//! showing frames of the chunk next to what the teacher and the student said and what happened, as in
//! the paper's qualitative figure; for steered runs, a row per candidate with the rejected ones marked.
//!
//! SVG keeps the text crisp and needs no font rasteriser; open it in any browser.
use std::fmt::Write;

/// One labelled image in a row.
#[derive(Debug, Clone)]
pub struct SheetImage {
    /// Caption above the image, e.g. `o_t` or `candidate 2 (rejected)`.
    pub caption: String,
    /// JPEG bytes.
    pub jpeg: Vec<u8>,
    /// Frame colour: None, or e.g. `#c0392b` for a rejected candidate.
    pub border: Option<String>,
}

/// One line of text next to the images.
#[derive(Debug, Clone)]
pub struct SheetLine {
    /// Bold prefix, e.g. `teacher [positive]`.
    pub label: String,
    pub text: String,
    /// Text colour (CSS).
    pub color: String,
}

/// One row of the sheet.
#[derive(Debug, Clone)]
pub struct SheetRow {
    pub title: String,
    pub images: Vec<SheetImage>,
    pub lines: Vec<SheetLine>,
}

/// Layout of the sheet.
#[derive(Debug, Clone)]
pub struct SheetLayout {
    /// Displayed image size (the JPEGs are scaled to it). Default 240 x 180.
    pub image_width: u32,
    pub image_height: u32,
    /// Width of the text column. Default 560.
    pub text_width: u32,
    /// Characters per text line before wrapping. Default 72.
    pub wrap: usize,
}

impl Default for SheetLayout {
    fn default() -> Self {
        SheetLayout {
            image_width: 240,
            image_height: 180,
            text_width: 560,
            wrap: 72,
        }
    }
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// Greedy word wrap at `width` characters.
pub fn wrap(text: &str, width: usize) -> Vec<String> {
    let mut lines = Vec::new();
    let mut cur = String::new();
    for word in text.split_whitespace() {
        if !cur.is_empty() && cur.chars().count() + 1 + word.chars().count() > width {
            lines.push(std::mem::take(&mut cur));
        }
        if !cur.is_empty() {
            cur.push(' ');
        }
        cur.push_str(word);
    }
    if !cur.is_empty() || lines.is_empty() {
        lines.push(cur);
    }
    lines
}

fn base64(bytes: &[u8]) -> String {
    use base64::Engine;
    base64::engine::general_purpose::STANDARD.encode(bytes)
}

/// The SVG of a contact sheet with a heading.
pub fn contact_sheet(heading: &str, rows: &[SheetRow], layout: &SheetLayout) -> String {
    const PAD: u32 = 12;
    const CAPTION: u32 = 18;
    const LINE: u32 = 17;
    let max_images = rows.iter().map(|r| r.images.len()).max().unwrap_or(0) as u32;
    let width = PAD + max_images * (layout.image_width + PAD) + layout.text_width + PAD;
    let mut body = String::new();
    let mut y = 40;
    for row in rows {
        let text_lines: Vec<(String, String, bool)> = row
            .lines
            .iter()
            .flat_map(|l| {
                let wrapped = wrap(&format!("{}: {}", l.label, l.text), layout.wrap);
                wrapped
                    .into_iter()
                    .enumerate()
                    .map(|(i, t)| (t, l.color.clone(), i == 0))
                    .collect::<Vec<_>>()
            })
            .collect();
        let text_h = CAPTION + text_lines.len() as u32 * LINE;
        let row_h = (CAPTION + layout.image_height).max(text_h) + PAD;
        let _ = writeln!(
            body,
            r#"<text x="{PAD}" y="{}" font-weight="bold" font-size="14">{}</text>"#,
            y + 14,
            escape(&row.title)
        );
        let top = y + CAPTION + 4;
        for (i, im) in row.images.iter().enumerate() {
            let x = PAD + i as u32 * (layout.image_width + PAD);
            let _ = writeln!(
                body,
                r#"<text x="{x}" y="{}" font-size="12" fill="{}">{}</text>"#,
                top + 12,
                im.border.as_deref().unwrap_or("#333"),
                escape(&im.caption)
            );
            let _ = writeln!(
                body,
                r#"<image x="{x}" y="{}" width="{}" height="{}" preserveAspectRatio="none" href="data:image/jpeg;base64,{}"/>"#,
                top + 16,
                layout.image_width,
                layout.image_height,
                base64(&im.jpeg)
            );
            if let Some(c) = &im.border {
                let _ = writeln!(
                    body,
                    r#"<rect x="{x}" y="{}" width="{}" height="{}" fill="none" stroke="{c}" stroke-width="4"/>"#,
                    top + 16,
                    layout.image_width,
                    layout.image_height
                );
            }
        }
        let tx = PAD + max_images * (layout.image_width + PAD);
        for (j, (t, color, first)) in text_lines.iter().enumerate() {
            let _ = writeln!(
                body,
                r#"<text x="{tx}" y="{}" font-size="13" fill="{color}"{}>{}</text>"#,
                top + 28 + j as u32 * LINE,
                if *first { r#" font-weight="600""# } else { "" },
                escape(t)
            );
        }
        y += row_h + CAPTION;
    }
    format!(
        r##"<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{}" font-family="Helvetica, Arial, sans-serif">
<rect width="100%" height="100%" fill="white"/>
<text x="{PAD}" y="24" font-size="18" font-weight="bold">{}</text>
{body}</svg>
"##,
        y + PAD,
        escape(heading)
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn words_wrap_and_base64_matches_the_standard() {
        assert_eq!(wrap("a bb ccc dddd", 6), vec!["a bb", "ccc", "dddd"]);
        assert_eq!(wrap("", 6), vec![""]);
        assert_eq!(base64(b"Man"), "TWFu");
        assert_eq!(base64(b"Ma"), "TWE=");
        assert_eq!(base64(b"M"), "TQ==");
    }

    #[test]
    fn a_sheet_embeds_every_image_and_escapes_text() {
        let row = SheetRow {
            title: "decision 3 <t=15>".into(),
            images: vec![
                SheetImage {
                    caption: "o_t".into(),
                    jpeg: vec![1, 2, 3],
                    border: None,
                },
                SheetImage {
                    caption: "rejected".into(),
                    jpeg: vec![4],
                    border: Some("#c0392b".into()),
                },
            ],
            lines: vec![SheetLine {
                label: "teacher [positive]".into(),
                text: "The arm moves & the drawer opens.".into(),
                color: "#1a5".into(),
            }],
        };
        let svg = contact_sheet("sheet", &[row], &SheetLayout::default());
        assert_eq!(svg.matches("<image ").count(), 2);
        assert!(svg.contains("decision 3 &lt;t=15&gt;"));
        assert!(svg.contains("moves &amp; the drawer"));
        assert!(svg.contains("stroke=\"#c0392b\""));
    }
}
