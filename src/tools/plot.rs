//! `levee plot DIR`: the pictures an engineer looks at, from a run's outputs, as PNG and SVG in
//! `DIR/plots/` (after the figures of the reference paper):
//!
//! * `uplift_profile`: pore pressure under the base at several upstream levels (Fig. 3);
//! * `settlement_tilt`: settlement and tilt of the structure against the upstream level (Fig. 5);
//! * `toe_porosity_gradient`: porosity and critical gradient at the downstream toe (Fig. 6);
//! * `exit_gradient_safety`: exit gradient and safety factor against piping (Fig. 7);
//! * `particles_side`: a side view of the grains at the end of the run coloured by their
//!   displacement since the structure was placed, with the structure's outline (Figs. 4, 8),
//!   from the run's checkpoints.
//!
//! Text is drawn with the DejaVu Sans font of the system (`fonts-dejavu-core` on Debian).

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use super::error::{Result, ToolError};
use plotters::coord::Shift;
use plotters::prelude::*;

use crate::run::checkpoint;
use crate::run::probes::{self, PROFILE_POINTS, ProbeSample};
use crate::run::stage::Stage;
use crate::run::state::RunState;

const FONT_PATHS: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
];

fn ensure_font() -> Result<()> {
    static DONE: OnceLock<Result<(), String>> = OnceLock::new();
    DONE.get_or_init(|| {
        for p in FONT_PATHS {
            if let Ok(bytes) = std::fs::read(p) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                return plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
                    .map_err(|_| format!("{p} is not a usable font"));
            }
        }
        Err(format!(
            "no DejaVu Sans font found (looked in {}); install fonts-dejavu-core",
            FONT_PATHS.join(", ")
        ))
    })
    .clone()
    .map_err(ToolError::Invalid)
}

fn range(v: &[f64]) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for &x in v.iter().filter(|x| x.is_finite()) {
        lo = lo.min(x);
        hi = hi.max(x);
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-12 {
        return (lo - 0.5, hi + 0.5);
    }
    let pad = 0.05 * (hi - lo);
    (lo - pad, hi + pad)
}

fn err<E: std::fmt::Debug>(e: E) -> ToolError {
    ToolError::invalid(format!("drawing: {e:?}"))
}

/// Stacked panels of series against one x axis.
fn panels<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    title: &str,
    x_label: &str,
    x: &[f64],
    series: &[(&str, &[f64])],
) -> Result<()> {
    root.fill(&WHITE).map_err(err)?;
    let root = root.titled(title, ("sans-serif", 22)).map_err(err)?;
    let areas = root.split_evenly((series.len(), 1));
    let (x0, x1) = range(x);
    for ((name, y), area) in series.iter().zip(areas) {
        let (y0, y1) = range(y);
        let mut chart = ChartBuilder::on(&area)
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(64)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc(x_label)
            .y_desc(*name)
            .label_style(("sans-serif", 14))
            .draw()
            .map_err(err)?;
        let pts: Vec<(f64, f64)> = x
            .iter()
            .zip(y.iter())
            .filter(|(a, b)| a.is_finite() && b.is_finite())
            .map(|(a, b)| (*a, *b))
            .collect();
        chart
            .draw_series(LineSeries::new(pts, BLUE.stroke_width(2)))
            .map_err(err)?;
    }
    root.present().map_err(err)?;
    Ok(())
}

/// Base pressure profiles at several heads.
fn profiles<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    curves: &[(f64, Vec<f64>)],
) -> Result<()> {
    root.fill(&WHITE).map_err(err)?;
    let all: Vec<f64> = curves.iter().flat_map(|c| c.1.iter().cloned()).collect();
    let (y0, y1) = range(&all);
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "Uplift pressure under the base (upstream at 0)",
            ("sans-serif", 22),
        )
        .margin(14)
        .x_label_area_size(40)
        .y_label_area_size(64)
        .build_cartesian_2d(0.0..1.0, y0..y1)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("position along the base / base length")
        .y_desc("pore pressure (kPa)")
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(err)?;
    for (k, (head, p)) in curves.iter().enumerate() {
        let colour = Palette99::pick(k).to_rgba();
        let pts: Vec<(f64, f64)> = p
            .iter()
            .enumerate()
            .filter(|(_, v)| v.is_finite())
            .map(|(i, v)| ((i as f64 + 0.5) / p.len() as f64, *v))
            .collect();
        chart
            .draw_series(LineSeries::new(pts, colour.stroke_width(2)))
            .map_err(err)?
            .label(format!("head {head:.2} m"))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .draw()
        .map_err(err)?;
    root.present().map_err(err)?;
    Ok(())
}

/// A colour from blue (0) through green to yellow (1).
fn ramp(t: f64) -> RGBColor {
    let t = t.clamp(0.0, 1.0);
    let (r, g, b) = if t < 0.5 {
        let u = t / 0.5;
        (
            0.27 * (1.0 - u) + 0.13 * u,
            0.0 + 0.57 * u,
            0.33 * (1.0 - u) + 0.55 * u,
        )
    } else {
        let u = (t - 0.5) / 0.5;
        (
            0.13 * (1.0 - u) + 0.99 * u,
            0.57 * (1.0 - u) + 0.91 * u,
            0.55 * (1.0 - u) + 0.14 * u,
        )
    };
    RGBColor((r * 255.0) as u8, (g * 255.0) as u8, (b * 255.0) as u8)
}

/// Grains (x–z side view, prototype m) coloured by displacement, and the structure outline.
fn side_view<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    grains: &[(f64, f64, f64, f64)],
    outline: &[(f64, f64)],
    max_disp: f64,
    extent: (f64, f64),
) -> Result<()> {
    root.fill(&WHITE).map_err(err)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!(
                "Grains at the end, coloured by displacement since the structure was placed (0 to {max_disp:.3} m and more)"
            ),
            ("sans-serif", 18),
        )
        .margin(14)
        .x_label_area_size(40)
        .y_label_area_size(56)
        .build_cartesian_2d(0.0..extent.0, 0.0..extent.1)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("x (m, prototype)")
        .y_desc("z (m)")
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(err)?;
    let px_per_m = {
        let (w, _) = chart.plotting_area().dim_in_pixel();
        w as f64 / extent.0
    };
    chart
        .draw_series(grains.iter().map(|&(x, z, r, d)| {
            let c = ramp(if max_disp > 0.0 { d / max_disp } else { 0.0 });
            Circle::new((x, z), ((r * px_per_m).max(1.0)) as i32, c.filled())
        }))
        .map_err(err)?;
    if !outline.is_empty() {
        let mut poly = outline.to_vec();
        poly.push(outline[0]);
        chart
            .draw_series(std::iter::once(PathElement::new(
                poly,
                BLACK.stroke_width(3),
            )))
            .map_err(err)?;
    }
    root.present().map_err(err)?;
    Ok(())
}

/// Writes every figure that the run's outputs allow; returns the files written.
/// Draws a figure as `OUT/STEM.png` and `OUT/STEM.svg` and notes both files.
macro_rules! figure {
    ($out:expr, $files:expr, $stem:expr, $size:expr, $draw:expr) => {{
        let png = $out.join(format!("{}.png", $stem));
        let svg = $out.join(format!("{}.svg", $stem));
        $draw(BitMapBackend::new(&png, $size).into_drawing_area())?;
        $draw(SVGBackend::new(&svg, $size).into_drawing_area())?;
        $files.push(png);
        $files.push(svg);
    }};
}

pub fn plot(dir: &Path) -> Result<Vec<PathBuf>> {
    ensure_font()?;
    let path = dir.join("probes.csv");
    let text =
        crate::files::read_text_limited(&path, crate::files::MAX_TABLE_BYTES, "probe table")?;
    let all = probes::read_csv(&text)
        .map_err(|e| ToolError::from(e).context(format!("reading {}", path.display())))?;
    let out = dir.join("plots");
    std::fs::create_dir_all(&out).map_err(ToolError::io("creating", &out))?;
    let mut files = Vec::new();
    // the samples of the rise stage, or all when there is none
    let rise: Vec<&ProbeSample> = all.iter().filter(|p| p.stage == Stage::Rise).collect();
    let rows: Vec<&ProbeSample> = if rise.is_empty() {
        all.iter().collect()
    } else {
        rise
    };
    if rows.is_empty() {
        return Err(ToolError::invalid(format!(
            "{} holds no probe samples to plot",
            path.display()
        )));
    }
    let pick = |f: fn(&ProbeSample) -> f64| -> Vec<f64> { rows.iter().map(|p| f(p)).collect() };
    let level = pick(|p| p.upstream_level_m);
    let x_label = "upstream level (m above the floor)";
    let (set, tilt) = (pick(|p| p.settlement_m), pick(|p| p.tilt_deg));
    figure!(out, files, "settlement_tilt", (900, 700), |a| panels(
        a,
        "Structure settlement and tilt",
        x_label,
        &level,
        &[("settlement (m)", &set), ("tilt (deg)", &tilt)]
    ));
    let (por, ic) = (pick(|p| p.toe_porosity), pick(|p| p.critical_gradient_toe));
    figure!(out, files, "toe_porosity_gradient", (900, 700), |a| panels(
        a,
        "Downstream toe: porosity and critical gradient",
        x_label,
        &level,
        &[("porosity", &por), ("critical gradient i_c", &ic)]
    ));
    let (ie, fs) = (
        pick(|p| p.exit_gradient_toe),
        pick(|p| p.safety_factor.unwrap_or(f64::NAN)),
    );
    figure!(out, files, "exit_gradient_safety", (900, 700), |a| panels(
        a,
        "Exit gradient and safety factor against piping",
        x_label,
        &level,
        &[("exit gradient i", &ie), ("FS = i_c / i", &fs)]
    ));
    // profiles at up to six heads spread over the rows
    let heads = pick(|p| p.head_m);
    let point = |p: &ProbeSample, k: usize| p.uplift_profile_kpa.get(k).copied();
    let prof: Vec<Vec<f64>> = (0..PROFILE_POINTS)
        .map(|k| {
            rows.iter()
                .map(|p| point(p, k).unwrap_or(f64::NAN))
                .collect()
        })
        .collect();
    let picks = 6.min(rows.len());
    let curves: Vec<(f64, Vec<f64>)> = (0..picks)
        .map(|j| {
            let i = if picks == 1 {
                0
            } else {
                j * (rows.len() - 1) / (picks - 1)
            };
            (heads[i], prof.iter().map(|c| c[i]).collect())
        })
        .collect();
    figure!(out, files, "uplift_profile", (900, 600), |a| profiles(
        a, &curves
    ));
    side_view_figure(dir, &out, &mut files)?;
    Ok(files)
}

/// The side view of the grains, coloured by displacement since the structure was placed, when
/// the run kept its checkpoints (`place_structure.ckpt` and `latest.ckpt`).
fn side_view_figure(dir: &Path, out: &Path, files: &mut Vec<PathBuf>) -> Result<()> {
    // the grains, when the run kept its checkpoints
    let ck = dir.join("checkpoints");
    let (placed, last) = (ck.join("place_structure.ckpt"), ck.join("latest.ckpt"));
    if placed.exists() && last.exists() {
        let a: RunState = checkpoint::load(&placed)?;
        let b: RunState = checkpoint::load(&last)?;
        let n = b.summary.scaling.get("length").map_or(1.0, |f| 1.0 / f);
        if let (Some(wa), Some(wb)) = (a.phase.dem(), b.phase.dem()) {
            let ps = &wb.particles;
            let mut grains = Vec::new();
            let mut max_d = 0.0f64;
            let mut extent = (0.0f64, 0.0f64);
            for k in 0..ps.len() {
                if ps.clump[k] != crate::physics::dem::particles::NO_CLUMP {
                    continue;
                }
                let id = ps.id[k];
                let p = ps.shape[k].pos;
                let p0 = wa.particles.position(id);
                let d = ((p[0] - p0[0]).powi(2) + (p[1] - p0[1]).powi(2) + (p[2] - p0[2]).powi(2))
                    .sqrt()
                    * n;
                max_d = max_d.max(d);
                extent.0 = extent.0.max(wb.params().domain.hi[0] * n);
                extent.1 = extent.1.max((p[2] + ps.shape[k].radius) * n);
                grains.push((p[0] * n, p[2] * n, ps.shape[k].radius * n, d));
            }
            // colour scale to the 95th percentile, so that a few stray grains do not wash out
            // the picture
            let mut ds: Vec<f64> = grains.iter().map(|g| g.3).collect();
            ds.sort_by(f64::total_cmp);
            if !ds.is_empty() {
                max_d = ds[(0.95 * (ds.len() - 1) as f64) as usize].max(1e-12);
            }
            let mut outline = Vec::new();
            if let Some(c) = wb.clumps.first() {
                // the box's corners in the x–z plane through the centre
                let members: Vec<nalgebra::Vector3<f64>> =
                    c.members.iter().map(|m| m.offset).collect();
                let lo = members
                    .iter()
                    .fold(nalgebra::Vector3::repeat(f64::INFINITY), |a, m| a.inf(m));
                let hi = members
                    .iter()
                    .fold(nalgebra::Vector3::repeat(f64::NEG_INFINITY), |a, m| {
                        a.sup(m)
                    });
                let r = wb.particles.shape
                    [wb.particles.index_of[c.members[0].id.0 as usize] as usize]
                    .radius;
                let (lo, hi) = (lo.add_scalar(-r), hi.add_scalar(r));
                // the body axis closest to world y is the one to flatten
                let ya = (0..3)
                    .max_by(|&i, &j| {
                        let e = |k: usize| {
                            c.orientation
                                .transform_vector(&nalgebra::Vector3::from_fn(|q, _| {
                                    (q == k) as u8 as f64
                                }))
                                .y
                                .abs()
                        };
                        e(i).total_cmp(&e(j))
                    })
                    .unwrap_or(1);
                let others: Vec<usize> = (0..3).filter(|&k| k != ya).collect();
                for (u, v) in [(0, 0), (1, 0), (1, 1), (0, 1)] {
                    let mut l = (lo + hi) * 0.5;
                    l[others[0]] = if u == 0 { lo[others[0]] } else { hi[others[0]] };
                    l[others[1]] = if v == 0 { lo[others[1]] } else { hi[others[1]] };
                    let w = c.pos + c.orientation.transform_vector(&l);
                    outline.push((w.x * n, w.z * n));
                    extent.1 = extent.1.max(w.z * n);
                }
            }
            let extent = (extent.0, extent.1 * 1.05);
            let aspect = (extent.1 / extent.0).clamp(0.2, 2.0);
            let size = (1200, (1200.0 * aspect) as u32 + 120);
            figure!(out, files, "particles_side", size, |a| side_view(
                a, &grains, &outline, max_d, extent
            ));
        }
    }
    Ok(())
}
