//! SVG plots of a report, drawn with `plotters`' SVG backend (text is SVG `<text>`: no fonts are
//! read at build or run time). Each function returns the SVG document as a string.
use plotters::coord::Shift;
use plotters::prelude::*;

use crate::verdict::{CalibrationBin, RocPoint};

/// A plot that could not be drawn (a `plotters` error, as text).
#[derive(Debug, thiserror::Error)]
#[error("drawing {plot}: {message}")]
pub struct PlotError {
    /// Which plot.
    pub plot: &'static str,
    /// What `plotters` said.
    pub message: String,
}

const SIZE: (u32, u32) = (640, 480);
/// Bar charts are wider: nine slot labels side by side.
const WIDE: (u32, u32) = (860, 480);
/// Bar charts leave room above 1 for the legend.
const BAR_TOP: f64 = 1.3;
const FONT: &str = "sans-serif";

/// The colour of the `i`-th series.
fn colour(i: usize) -> RGBColor {
    const PALETTE: [RGBColor; 8] = [
        RGBColor(31, 119, 180),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
        RGBColor(227, 119, 194),
        RGBColor(127, 127, 127),
    ];
    PALETTE[i % PALETTE.len()]
}

fn draw<F>(plot: &'static str, size: (u32, u32), f: F) -> Result<String, PlotError>
where
    F: FnOnce(
        &DrawingArea<SVGBackend<'_>, Shift>,
    ) -> Result<(), Box<dyn std::error::Error + 'static>>,
{
    let mut out = String::new();
    {
        let root = SVGBackend::with_string(&mut out, size).into_drawing_area();
        let result = root
            .fill(&WHITE)
            .map_err(|e| Box::new(e) as Box<dyn std::error::Error>)
            .and_then(|_| f(&root))
            .and_then(|_| root.present().map_err(|e| Box::new(e) as _));
        result.map_err(|e| PlotError {
            plot,
            message: e.to_string(),
        })?;
    }
    Ok(out)
}

fn legend_line(c: RGBColor) -> impl Fn((i32, i32)) -> PathElement<(i32, i32)> {
    move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2))
}

/// Reliability diagram: empirical positive rate against mean predicted `p_positive` per non-empty
/// bin, one line per method, and the diagonal of perfect calibration.
pub fn calibration_svg(series: &[(String, Vec<CalibrationBin>)]) -> Result<String, PlotError> {
    draw("calibration curve", SIZE, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption("Verdict calibration", (FONT, 20))
            .margin(15)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(0f64..1f64, 0f64..1f64)?;
        chart
            .configure_mesh()
            .light_line_style(WHITE)
            .x_desc("mean predicted p(positive)")
            .y_desc("teacher positive rate")
            .draw()?;
        chart
            .draw_series(LineSeries::new(
                [(0.0, 0.0), (1.0, 1.0)],
                BLACK.mix(0.4).stroke_width(1),
            ))?
            .label("perfect")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK.mix(0.4)));
        for (i, (name, bins)) in series.iter().enumerate() {
            let c = colour(i);
            let pts: Vec<(f64, f64)> = bins
                .iter()
                .filter_map(|b| Some((b.mean_p?, b.positive_rate?)))
                .collect();
            chart
                .draw_series(LineSeries::new(pts.clone(), c.stroke_width(2)))?
                .label(name.as_str())
                .legend(legend_line(c));
            chart.draw_series(pts.iter().map(|&p| Circle::new(p, 4, c.filled())))?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
        Ok(())
    })
}

/// ROC curves, one per method, labelled with their AUC, and the chance diagonal.
pub fn roc_svg(series: &[(String, Vec<RocPoint>, f64)]) -> Result<String, PlotError> {
    draw("ROC curve", SIZE, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption("Verdict ROC (positive = teacher Positive)", (FONT, 20))
            .margin(15)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(0f64..1f64, 0f64..1f64)?;
        chart
            .configure_mesh()
            .light_line_style(WHITE)
            .x_desc("false positive rate")
            .y_desc("true positive rate")
            .draw()?;
        chart
            .draw_series(LineSeries::new([(0.0, 0.0), (1.0, 1.0)], BLACK.mix(0.4)))?
            .label("chance")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK.mix(0.4)));
        for (i, (name, points, auc)) in series.iter().enumerate() {
            let c = colour(i);
            chart
                .draw_series(LineSeries::new(
                    points.iter().map(|p| (p.fpr, p.tpr)),
                    c.stroke_width(2),
                ))?
                .label(format!("{name} (AUC {auc:.3})"))
                .legend(legend_line(c));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
        Ok(())
    })
}

/// Grouped bars: one group per category (`labels`), one bar per series; `None` leaves a gap.
pub fn grouped_bars_svg(
    title: &str,
    y_desc: &str,
    labels: &[String],
    series: &[(String, Vec<Option<f64>>)],
) -> Result<String, PlotError> {
    draw("bar chart", WIDE, |root| {
        let groups = labels.len().max(1);
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FONT, 20))
            .margin(15)
            .x_label_area_size(60)
            .y_label_area_size(50)
            .build_cartesian_2d(0f64..groups as f64, 0f64..BAR_TOP)?;
        let label_of = |x: &f64| -> String {
            let i = x.floor() as usize;
            if (x - x.floor() - 0.5).abs() < 1e-9 {
                labels.get(i).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        };
        chart
            .configure_mesh()
            .light_line_style(WHITE)
            .disable_x_mesh()
            .x_labels(groups * 2 + 1)
            .x_label_formatter(&label_of)
            .x_label_style((FONT, 11))
            .y_desc(y_desc)
            .draw()?;
        let n = series.len().max(1) as f64;
        let width = 0.8 / n;
        for (s, (name, values)) in series.iter().enumerate() {
            let c = colour(s);
            let bars = values.iter().enumerate().filter_map(|(g, v)| {
                let v = (*v)?;
                let x0 = g as f64 + 0.1 + s as f64 * width;
                Some(Rectangle::new([(x0, 0.0), (x0 + width, v)], c.filled()))
            });
            chart
                .draw_series(bars)?
                .label(name.as_str())
                .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 15, y + 5)], c.filled()));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
        Ok(())
    })
}

/// One bar with a confidence interval.
#[derive(Debug, Clone, PartialEq)]
pub struct IntervalBar {
    /// Group label (e.g. the task and judge).
    pub group: String,
    /// Series label (e.g. `base`, `steered`).
    pub series: String,
    /// Bar height.
    pub value: f64,
    /// Interval low and high.
    pub lo: f64,
    /// Interval high.
    pub hi: f64,
}

/// Bars with interval whiskers, grouped by [`IntervalBar::group`], coloured by series (in the order
/// the series first appear).
pub fn interval_bars_svg(
    title: &str,
    y_desc: &str,
    bars: &[IntervalBar],
) -> Result<String, PlotError> {
    let mut groups: Vec<&str> = Vec::new();
    let mut series: Vec<&str> = Vec::new();
    for b in bars {
        if !groups.contains(&b.group.as_str()) {
            groups.push(&b.group);
        }
        if !series.contains(&b.series.as_str()) {
            series.push(&b.series);
        }
    }
    let labels: Vec<String> = groups.iter().map(|g| g.to_string()).collect();
    draw("interval bar chart", SIZE, |root| {
        let ng = groups.len().max(1);
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FONT, 20))
            .margin(15)
            .x_label_area_size(60)
            .y_label_area_size(50)
            .build_cartesian_2d(0f64..ng as f64, 0f64..BAR_TOP)?;
        let label_of = |x: &f64| -> String {
            let i = x.floor() as usize;
            if (x - x.floor() - 0.5).abs() < 1e-9 {
                labels.get(i).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        };
        chart
            .configure_mesh()
            .light_line_style(WHITE)
            .disable_x_mesh()
            .x_labels(ng * 2 + 1)
            .x_label_formatter(&label_of)
            .y_desc(y_desc)
            .draw()?;
        let width = 0.8 / series.len().max(1) as f64;
        for (s, name) in series.iter().enumerate() {
            let c = colour(s);
            let mine: Vec<(f64, &IntervalBar)> = bars
                .iter()
                .filter(|b| b.series == *name)
                .map(|b| {
                    let g = groups.iter().position(|g| *g == b.group).unwrap_or(0);
                    (g as f64 + 0.1 + s as f64 * width, b)
                })
                .collect();
            chart
                .draw_series(mine.iter().map(|(x0, b)| {
                    Rectangle::new([(*x0, 0.0), (x0 + width, b.value)], c.mix(0.8).filled())
                }))?
                .label(*name)
                .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 15, y + 5)], c.filled()));
            for (x0, b) in &mine {
                let xm = x0 + width / 2.0;
                let cap = width / 4.0;
                for segment in [
                    vec![(xm, b.lo), (xm, b.hi)],
                    vec![(xm - cap, b.lo), (xm + cap, b.lo)],
                    vec![(xm - cap, b.hi), (xm + cap, b.hi)],
                ] {
                    chart.draw_series(std::iter::once(PathElement::new(
                        segment,
                        BLACK.stroke_width(2),
                    )))?;
                }
            }
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::verdict::{calibration, roc_curve};

    #[test]
    fn plots_are_svg_documents() {
        let pairs = [(0.9, true), (0.2, false), (0.6, true), (0.4, false)];
        let (bins, _) = calibration(&pairs);
        let svg = calibration_svg(&[("dillo".into(), bins)]).unwrap();
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        assert!(svg.contains("dillo"));
        let svg = roc_svg(&[("zs".into(), roc_curve(&pairs), 1.0)]).unwrap();
        assert!(svg.contains("zs (AUC 1.000)"));
        let svg = grouped_bars_svg(
            "T2O per slot",
            "accuracy",
            &["robot_x".into(), "robot_y".into()],
            &[("dillo".into(), vec![Some(0.5), None])],
        )
        .unwrap();
        assert!(svg.contains("robot_x") && svg.contains("<rect"));
        let svg = interval_bars_svg(
            "Steering",
            "success rate",
            &[
                IntervalBar {
                    group: "soccer".into(),
                    series: "base".into(),
                    value: 0.5,
                    lo: 0.3,
                    hi: 0.7,
                },
                IntervalBar {
                    group: "soccer".into(),
                    series: "steered".into(),
                    value: 0.6,
                    lo: 0.4,
                    hi: 0.8,
                },
            ],
        )
        .unwrap();
        assert!(svg.contains("steered") && svg.contains("soccer"));
    }
}
