//! `table2.md` (the paper's Table II with the U tests) and `report.html`: one self-contained
//! page (figures embedded as base64 PNG) with the tables, figures, coverage per query and the
//! conventions used.

use std::path::Path;

use base64::Engine;

use super::figures::format_p;
use super::{group_label, Study, StudyMetric, COMPARED};
use crate::error::{io_err, Result};
use crate::stats::{format_mean_sd, stars};

/// The U test of `metric` as table cells: U, p (with stars), r, n per group.
fn test_cells(s: &Study, metric: StudyMetric) -> [String; 4] {
    let Some(c) = s.comparisons.iter().find(|c| c.metric == metric.key()) else {
        return ["–".into(), "–".into(), "–".into(), "–".into()];
    };
    let n = format!("{} / {}", c.n_first, c.n_second);
    match &c.test {
        Some(t) => [
            format!("{}", t.u1),
            format!("{} {}", format_p(t.p_value), stars(t.p_value)),
            format!("{:+.2}", t.rank_biserial),
            n,
        ],
        // Why: in the notes under the table.
        None => ["–".into(), "no test".into(), "–".into(), n],
    }
}

/// Table II as Markdown: mean ± SD per group, then U (low PGY's U₁), p, r and n.
pub fn table2_markdown(s: &Study) -> String {
    let mut out = String::from(
        "# Skill metrics by group (Table II)\n\nMean ± SD per group; lower is better for every \
         metric but the wall inspected (%), where higher is.\n",
    );
    out += &format!(
        "Mann-Whitney U (two-sided) of {} vs {}: U = U₁ of {}, r = 2U₁/(n₁n₂) − 1 (r > 0: {} \
         larger).\n\n",
        group_label(COMPARED.0),
        group_label(COMPARED.1),
        group_label(COMPARED.0),
        group_label(COMPARED.0)
    );
    out += "| Metric |";
    for g in &s.groups {
        out += &format!(" {} (n = {}) |", g.label, g.queries);
    }
    out += &format!(
        " U | p | r | n ({} / {}) |\n|---|",
        group_label(COMPARED.0),
        group_label(COMPARED.1)
    );
    for _ in &s.groups {
        out += "---|";
    }
    out += "---|---|---|---|\n";
    for m in StudyMetric::ALL {
        out += &format!(
            "| {} ({}) |",
            m.description(),
            m.label_with_unit_in_parens()
        );
        for g in &s.groups {
            let cell = g
                .metrics
                .get(m.key())
                .map(|x| format_mean_sd(x, m.decimals()))
                .unwrap_or_else(|| "–".into());
            out += &format!(" {cell} |");
        }
        for c in test_cells(s, m) {
            out += &format!(" {c} |");
        }
        out += "\n";
    }
    let mut notes: Vec<String> = s
        .comparisons
        .iter()
        .filter_map(|c| c.test.as_ref().map(|t| (c, t)))
        .flat_map(|(c, t)| {
            t.notes
                .iter()
                .map(move |n| format!("{}: {n} ({})", metric_label(&c.metric), method_name(t)))
        })
        .collect();
    notes.extend(untested(s));
    if !notes.is_empty() {
        out += "\nNotes:\n";
        for n in notes {
            out += &format!("- {n}\n");
        }
    }
    if let Some(t) = &s.truth_check {
        out += &truth_check_markdown(t);
    }
    out
}

/// The localized metrics against the truth of the same frames: the error per metric, and the
/// group comparison on the truth beside the localized one.
pub fn truth_check_markdown(t: &super::TruthCheck) -> String {
    let mut out = format!(
        "\n## Against the ground truth ({} synthetic queries)\n\nError of the localized value \
         (localized − truth of the same frames):\n\n| Metric | n | bias | MAE | worst (query) \
         |\n|---|---|---|---|---|\n",
        t.queries
    );
    for e in &t.errors {
        let m = StudyMetric::ALL
            .into_iter()
            .find(|m| m.key() == e.metric)
            .map_or(e.metric.clone(), |m| m.label_with_unit_in_parens());
        out += &format!(
            "| {m} | {} | {} | {} | {} ({}) |\n",
            e.n,
            opt(e.bias, 3),
            opt(e.mae, 3),
            opt(e.worst, 3),
            e.worst_query.as_deref().unwrap_or("–")
        );
    }
    out += &format!(
        "\nOn the truth ({} vs {}; mean ± SD, U, p, r), and whether the order of the group \
         means is the localized one:\n\n| Metric |",
        group_label(COMPARED.0),
        group_label(COMPARED.1)
    );
    for g in &t.groups {
        out += &format!(" {} (n = {}) |", g.label, g.queries);
    }
    out += " U | p | r | same order |\n|---|";
    for _ in &t.groups {
        out += "---|";
    }
    out += "---|---|---|---|\n";
    for m in StudyMetric::ALL {
        out += &format!("| {} |", m.label_with_unit_in_parens());
        for g in &t.groups {
            let cell = g
                .metrics
                .get(m.key())
                .map(|x| format_mean_sd(x, m.decimals()))
                .unwrap_or_else(|| "–".into());
            out += &format!(" {cell} |");
        }
        let c = t.comparisons.iter().find(|c| c.metric == m.key());
        match c.and_then(|c| c.test.as_ref()) {
            Some(x) => {
                out += &format!(
                    " {} | {} {} | {:+.2} |",
                    x.u1,
                    format_p(x.p_value),
                    stars(x.p_value),
                    x.rank_biserial
                )
            }
            None => out += " – | no test | – |",
        }
        let same = t
            .ordering
            .iter()
            .find(|o| o.metric == m.key())
            .map_or("–".to_string(), |o| {
                if o.same {
                    "yes".into()
                } else {
                    format!("no (localized {})", o.localized.join(" < "))
                }
            });
        out += &format!(" {same} |\n");
    }
    out
}

/// Why a metric has no test.
fn untested(s: &Study) -> Vec<String> {
    s.comparisons
        .iter()
        .filter_map(|c| {
            c.message
                .as_ref()
                .map(|m| format!("{}: {m}", metric_label(&c.metric)))
        })
        .collect()
}

/// A metric's name as the tables show it (`T_adj, s/mm`), never its key.
fn metric_label(key: &str) -> String {
    StudyMetric::ALL
        .into_iter()
        .find(|m| m.key() == key)
        .map_or(key.to_string(), |m| m.label_with_unit_in_parens())
}

fn method_name(t: &crate::stats::MannWhitney) -> &'static str {
    match t.method {
        crate::stats::MwuMethod::Exact => "exact",
        _ => "normal approximation",
    }
}

/// [`truth_check_markdown`] as HTML tables.
fn truth_check_html(t: &super::TruthCheck) -> String {
    let label = |key: &str| {
        StudyMetric::ALL
            .into_iter()
            .find(|m| m.key() == key)
            .map_or(key.to_string(), |m| m.label_with_unit_in_parens())
    };
    let mut h = format!(
        "<h2>Against the ground truth ({} synthetic queries)</h2>\n<p>Error of the localized \
         value (localized − truth of the same frames).</p>\n<table><tr><th>Metric</th><th>n</th>\
         <th>bias</th><th>MAE</th><th>worst (query)</th></tr>\n",
        t.queries
    );
    for e in &t.errors {
        h += &format!(
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{} ({})</td></tr>\n",
            esc(&label(&e.metric)),
            e.n,
            opt(e.bias, 3),
            opt(e.mae, 3),
            opt(e.worst, 3),
            esc(e.worst_query.as_deref().unwrap_or("–"))
        );
    }
    h += "</table>\n<p>Table II on the truth, and whether the order of the group means is the \
          localized one.</p>\n<table><tr><th>Metric</th>";
    for g in &t.groups {
        h += &format!("<th>{} (n = {})</th>", esc(&g.label), g.queries);
    }
    h += "<th>U</th><th>p</th><th>r</th><th>same order</th></tr>\n";
    for m in StudyMetric::ALL {
        h += &format!("<tr><td>{}</td>", esc(&m.label_with_unit_in_parens()));
        for g in &t.groups {
            let cell = g
                .metrics
                .get(m.key())
                .map(|x| format_mean_sd(x, m.decimals()))
                .unwrap_or_else(|| "–".into());
            h += &format!("<td>{}</td>", esc(&cell));
        }
        match t
            .comparisons
            .iter()
            .find(|c| c.metric == m.key())
            .and_then(|c| c.test.as_ref())
        {
            Some(x) => {
                h += &format!(
                    "<td>{}</td><td>{} {}</td><td>{:+.2}</td>",
                    x.u1,
                    format_p(x.p_value),
                    stars(x.p_value),
                    x.rank_biserial
                )
            }
            None => h += "<td>–</td><td>no test</td><td>–</td>",
        }
        let same = t
            .ordering
            .iter()
            .find(|o| o.metric == m.key())
            .map_or("–".to_string(), |o| {
                if o.same {
                    "yes".into()
                } else {
                    "no".into()
                }
            });
        h += &format!("<td>{same}</td></tr>\n");
    }
    h + "</table>\n"
}

/// Per query: which calyces were reached, missed or unknown, when, and how close the tip came
/// to the wall.
fn calyces_html(s: &Study) -> String {
    let with: Vec<&super::StudyQuery> = s
        .queries
        .iter()
        .filter(|q| q.metrics.anatomy.is_some())
        .collect();
    if with.is_empty() {
        return String::new();
    }
    let mut h = String::from(
        "<h2>Calyces reached and missed</h2>\n<p>A calyx is <b>visited</b> when a localized \
         frame was inside it, <b>missed</b> when none was and no stretch without localization \
         was long enough to hide a visit, and <b>unknown</b> otherwise (the stretches are \
         given): a gap is never counted as a miss. Times are seconds of video; <i>inspected</i>: \
         the scope looked into the cup from inside it. Wall: the tip's closest distance to the \
         CT surface, and the time and episodes closer than the threshold.</p>\n",
    );
    for q in with {
        let a = q.metrics.anatomy.as_ref().expect("filtered");
        let wall = a.wall.as_ref().map_or("no CT surface".to_string(), |w| {
            format!(
                "closest {} mm; {:.1} s in {} episodes closer than {} mm",
                opt(w.min_mm, 2),
                w.close_s,
                w.close_episodes,
                w.threshold_mm
            )
        });
        h += &format!(
            "<h3>{} / {} ({}, {})</h3>\n<p>{} of {} calyces visited, {} missed, {} unknown, {} \
             inspected; order {}; {} re-entries, {} returns through the pelvis. Wall: {}.</p>\n\
             <table><tr><th>Calyx</th><th>Where</th><th>Status</th><th>First entry (s)</th>\
             <th>Time (s)</th><th>Entries</th><th>Depth</th><th>Inspected</th>\
             <th>Closest to wall (mm)</th><th>Could hide a visit (s)</th></tr>\n",
            esc(&q.phantom),
            esc(&q.query),
            esc(&q.participant),
            esc(&group_label(&q.group)),
            a.calyces_visited,
            a.calyces_total,
            a.calyces_missed,
            a.calyces_unknown,
            a.calyces_inspected,
            if a.order.is_empty() {
                "–".to_string()
            } else {
                esc(&a.order.join(" → "))
            },
            a.reentries,
            a.pelvis_crossings,
            esc(&wall),
        );
        for c in &a.calyces {
            let mut gaps: Vec<String> = c
                .gaps
                .iter()
                .take(4)
                .map(|g| format!("{:.1}–{:.1}", g.start_s, g.end_s))
                .collect();
            if c.gaps.len() > 4 {
                gaps.push(format!("and {} more", c.gaps.len() - 4));
            }
            h += &format!(
                "<tr class=\"{}\"><td>{}</td><td class=\"l\">{}</td><td class=\"l\">{}</td><td>{}</td><td>{:.1}</td>\
                 <td>{}</td><td>{}</td><td>{}</td><td>{}</td><td class=\"l\">{}</td></tr>\n",
                c.status.as_str(),
                esc(&c.id),
                esc(&c.name),
                c.status.as_str(),
                opt(c.first_entry_s, 1),
                c.time_s,
                c.entries,
                if c.entries > 0 {
                    format!("{:.0}%", 100.0 * c.max_depth)
                } else {
                    "–".into()
                },
                if c.inspected { "yes" } else { "no" },
                opt(c.min_wall_mm, 2),
                esc(&gaps.join(", ")),
            );
        }
        h += "</table>\n";
    }
    h
}

/// HTML-escape text (also for the phantom's report.html).
pub(crate) fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

fn img(dir: &Path, rel_png: &str, alt: &str) -> Result<String> {
    let path = dir.join(rel_png);
    let bytes = std::fs::read(&path).map_err(io_err(&path))?;
    let b64 = base64::engine::general_purpose::STANDARD.encode(bytes);
    let svg = rel_png.trim_end_matches(".png").to_string() + ".svg";
    Ok(format!(
        "<figure><img src=\"data:image/png;base64,{b64}\" alt=\"{}\" data-file=\"{}\">\
         <figcaption>{} — <code>{}</code>, <code>{}</code></figcaption></figure>\n",
        esc(alt),
        esc(rel_png),
        esc(alt),
        esc(rel_png),
        esc(&svg)
    ))
}

fn opt(v: Option<f64>, d: usize) -> String {
    v.map_or("–".into(), |x| format!("{x:.d$}"))
}

/// "Can these trajectories be trusted?": per query what was localized and, where an EM
/// export exists, how far it is from it (by route), with a plain reading.
fn trust_html(s: &Study) -> String {
    let mut h = String::from(
        "<h2>Can these trajectories be trusted?</h2>\n<p>Every number below comes from the \
         trajectories in the next tables. <b>Coverage</b> is the share of a video's frames RAUL \
         placed; frames it could not place are left out, never guessed, and a lost stretch \
         takes its path with it (measured on synthetic truth: L_norm falls by about 1% per 1% \
         of frames lost in bursts; T_adj hardly moves). The <b>EM error</b> is the distance \
         between RAUL's camera positions and an electromagnetic tracker's after the best rigid \
         fit (RMSE, mm), and the viewing-direction error with the scope's roll left out \
         (degrees); the paper reports 0.5 ± 0.1 mm. <b>By route</b> splits the error by how a \
         frame was placed (against the reference, through a rotated copy, in a later round, or \
         by the mapper through the query's own links).</p>\n",
    );
    h += "<table><tr><th>Phantom</th><th>Query</th><th>Group</th><th>Coverage</th>\
          <th>EM translation RMSE (mm)</th><th>EM viewing direction (°)</th><th>Frames &gt; 5 mm</th>\
          <th>By route: RMSE (mm, frames)</th></tr>\n";
    let (mut with_em, mut low_cov) = (0, 0);
    for q in &s.queries {
        if q.coverage < 0.7 {
            low_cov += 1;
        }
        let (t, r, o, routes) = match &q.accuracy {
            Some(a) => {
                with_em += 1;
                (
                    format!("{:.2}", a.translation_rmse_mm),
                    format!("{:.1}", a.rotation_rmse_deg),
                    format!("{:.1}%", a.over_5mm_pct),
                    a.by_route
                        .iter()
                        .map(|r| {
                            format!(
                                "{} {} ({})",
                                r.route.replace('_', " "),
                                opt(r.translation_rmse_mm, 2),
                                r.frames
                            )
                        })
                        .collect::<Vec<_>>()
                        .join("; "),
                )
            }
            None => (
                "no EM".into(),
                "–".into(),
                "–".into(),
                "no EM export: accuracy not measured".into(),
            ),
        };
        h += &format!(
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{:.1}%</td><td>{}</td><td>{}</td><td>{}</td><td style=\"text-align:left\">{}</td></tr>\n",
            esc(&q.phantom),
            esc(&q.query),
            esc(&group_label(&q.group)),
            100.0 * q.coverage,
            esc(&t),
            esc(&r),
            esc(&o),
            esc(&routes)
        );
    }
    h += "</table>\n<p>";
    h += &format!(
        "{with_em} of {} queries have an EM track to check against. ",
        s.queries.len()
    );
    if low_cov > 0 {
        h += &format!(
            "<span class=\"warn\">{low_cov} quer{} localized less than 70% of the frames: \
             their path lengths are short by roughly the share lost.</span> ",
            if low_cov == 1 { "y" } else { "ies" }
        );
    }
    h += "The reference's fit to the CT (first table) is the mean distance of its 3-D points \
          to the CT surface and the 95th percentile of the distances both ways (HD95).</p>\n";
    h
}

/// The report page; `dir` holds the figures (the study folder being written).
/// One interactive 3-D view per phantom with a CT surface: its localized queries' trajectories
/// and calyces (`view3d`), and the viewer's script once.
fn views_html(s: &Study) -> String {
    let mut h = String::new();
    for (i, p) in s.phantoms.iter().enumerate() {
        let Some(mesh) = &p.ct_mesh else { continue };
        let queries: Vec<crate::view3d::ViewQuery> = s
            .queries
            .iter()
            .filter(|q| q.phantom == p.name && q.source == super::TrajectorySource::Localized)
            .filter_map(|q| {
                crate::pipeline::report::view_query_of(
                    &q.query,
                    &q.group,
                    &q.trajectory_csv,
                    &q.metrics,
                )
            })
            .collect();
        if queries.is_empty() {
            continue;
        }
        let frame = crate::config::PhantomConfig::load(&p.config)
            .map(|c| crate::pipeline::report::frame_name(&c))
            .unwrap_or("RAS");
        if let Some(v) =
            crate::view3d::fragment_for_mesh(&format!("view-{i}"), mesh, frame, &queries)
        {
            h += &format!("<h3 class=\"phantom-view\">{}</h3>\n{v}\n", esc(&p.name));
        }
    }
    if h.is_empty() {
        return h;
    }
    format!(
        "<h2>Trajectories in 3-D</h2>\n<style>{}</style>\n{h}{}\n",
        crate::view3d::STYLE,
        crate::view3d::script()
    )
}

/// The page's head and style, when and with what it was made, and the phantoms.
fn head_html(s: &Study) -> String {
    let mut h = String::from(
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\
         <title>RAUL skill study</title>\n<style>\
         body{font-family:sans-serif;max-width:1180px;margin:24px auto;padding:0 12px;color:#222}\
         table{border-collapse:collapse;margin:8px 0 16px}th,td{border:1px solid #bbb;padding:4px 8px;text-align:right}td{white-space:nowrap}\
         th{background:#eef}td:first-child,th:first-child{text-align:left}\
         .grid{display:grid;grid-template-columns:1fr 1fr;gap:8px}figure{margin:8px 0}\
         figure img{max-width:100%;border:1px solid #ddd}figcaption{font-size:12px;color:#555}\
         .warn{color:#a40}code{font-size:12px}dt{font-weight:bold;margin-top:6px}\
         td.l{text-align:left;white-space:normal}tr.missed td{background:#fdd}tr.unknown td{background:#ffe9b3}tr.visited td{background:#e6f4e6}\
         </style></head><body>\n<h1>RAUL skill study</h1>\n",
    );
    h += &format!(
        "<p class=\"made\">Made {} with RAUL {} from {} queries of {} phantom(s).</p>\n",
        esc(&s.created_utc.replacen('T', " ", 1).replace('Z', " UTC")),
        esc(&s.raul_version),
        s.queries.len(),
        s.phantoms.len(),
    );
    h += "<table><tr><th>Phantom</th><th>Config</th><th>Config SHA-256</th><th>Queries</th>\
          <th>Without metrics</th><th>Reference on the CT: mean error / HD95 (mm)</th></tr>\n";
    for p in &s.phantoms {
        h += &format!(
            "<tr><td>{}</td><td><code>{}</code></td><td><code title=\"{}\">{}</code></td><td>{}</td><td>{}</td><td>{}</td></tr>\n",
            esc(&p.name),
            esc(&p.config.display().to_string()),
            esc(&p.config_sha256),
            esc(p.config_sha256.get(..12).unwrap_or(&p.config_sha256)),
            p.queries,
            esc(&p.without_metrics.join(", ")),
            p.registration.as_ref().map_or("not registered".into(), |r| format!(
                "{:.2} / {:.2}",
                r.mean_point_error_mm, r.hd95_mm
            )),
        );
    }
    h += "</table>\n";
    h
}

/// Table II: the metrics by group with the U tests, how to read them, and their notes.
fn table2_html(s: &Study) -> String {
    let mut h = String::new();
    // Table II.
    h += "<h2>Skill metrics by group (Table II)</h2>\n<p>Mean ± SD; lower is better for every metric but the wall inspected (%), where higher is. \
          Mann-Whitney U, two-sided, ";
    h += &format!(
        "{} vs {} (U = U₁ of {}; r &gt; 0: {} larger).</p>\n<table><tr><th>Metric</th>",
        group_label(COMPARED.0),
        group_label(COMPARED.1),
        group_label(COMPARED.0),
        group_label(COMPARED.0)
    );
    for g in &s.groups {
        h += &format!("<th>{} (n = {})</th>", esc(&g.label), g.queries);
    }
    h += &format!(
        "<th>U</th><th>p</th><th>r</th><th>n ({} / {})</th></tr>\n",
        group_label(COMPARED.0),
        group_label(COMPARED.1)
    );
    for m in StudyMetric::ALL {
        h += &format!(
            "<tr><td>{} ({})</td>",
            m.description(),
            esc(&m.label_with_unit_in_parens())
        );
        for g in &s.groups {
            let cell = g
                .metrics
                .get(m.key())
                .map(|x| format_mean_sd(x, m.decimals()))
                .unwrap_or_else(|| "–".into());
            h += &format!("<td>{}</td>", esc(&cell));
        }
        for c in test_cells(s, m) {
            h += &format!("<td>{}</td>", esc(&c));
        }
        h += "</tr>\n";
    }
    h += "</table>\n<p>How to read them:</p><ul>";
    for m in StudyMetric::ALL {
        h += &format!("<li><b>{}</b>: {}</li>", esc(m.label()), esc(m.reading()));
    }
    h += "</ul>\n";
    let mut notes: Vec<String> = s
        .comparisons
        .iter()
        .filter_map(|c| c.test.as_ref().map(|t| (c, t)))
        .flat_map(|(c, t)| {
            t.notes.iter().map(move |n| match t.z {
                Some(z) => format!(
                    "{}: {n} ({}, z = {z:.3})",
                    metric_label(&c.metric),
                    method_name(t)
                ),
                None => format!("{}: {n} ({})", metric_label(&c.metric), method_name(t)),
            })
        })
        .collect();
    notes.extend(untested(s));
    if !notes.is_empty() {
        h += "<ul>";
        for n in notes {
            h += &format!("<li>{}</li>", esc(&n));
        }
        h += "</ul>\n";
    }

    if s.queries
        .iter()
        .any(|q| q.source == super::TrajectorySource::Truth)
    {
        h += "<p>Every metric here is computed on the <b>ground-truth</b> trajectories of \
              synthetic phantoms (<code>raul study --truth</code>), not on localized ones.</p>\n";
    }
    if let Some(t) = &s.truth_check {
        h += &truth_check_html(t);
    }
    h
}

/// The box plots of every metric across the skill groups (Figs. 5–6).
fn box_plots_html(dir: &Path) -> Result<String> {
    let mut h = String::new();
    // Box plots.
    h += "<h2>Metrics across skill groups (Figs. 5–6)</h2>\n<div class=\"grid\">\n";
    for m in StudyMetric::ALL {
        h += &img(
            dir,
            &format!("figures/box_{}.png", m.key()),
            &format!("{} across skill groups", m.label()),
        )?;
    }
    h += "</div>\n";
    Ok(h)
}

/// Every query's metrics and coverage, and the queries' warnings.
fn queries_html(s: &Study) -> String {
    let mut h = String::new();
    // Per query.
    h += "<h2>Queries: metrics and coverage</h2>\n<table><tr><th>Phantom</th><th>Query</th>\
          <th>Participant</th><th>Group</th><th>Coverage</th><th>Frames</th><th>T (s)</th>\
          <th>L (mm)</th><th>L_norm</th><th>T_adj (s/mm)</th><th>LDLJ_t</th><th>LDLJ_a</th>\
          <th title=\"time bridged by interpolation across short unlocalized stretches\">Interpolated (s)</th>\
          <th title=\"time in long unlocalized stretches, where the trajectory is split\">Split (s)</th></tr>\n";
    for q in &s.queries {
        let m = &q.metrics;
        h += &format!(
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{:.1}%</td><td>{}/{}</td>\
             <td>{:.2}</td><td>{:.2}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{:.2}</td><td>{:.2}</td></tr>\n",
            esc(&q.phantom),
            esc(&q.query),
            esc(&q.participant),
            esc(&group_label(&q.group)),
            100.0 * q.coverage,
            m.frames.localized,
            m.frames.total,
            m.duration_s,
            m.path_length_mm,
            opt(m.path_length_norm, 3),
            opt(m.duration_adj_s_per_mm, 4),
            opt(m.ldlj_t, 2),
            opt(m.ldlj_a, 2),
            m.gaps.interpolated_s,
            m.gaps.split_s,
        );
    }
    h += "</table>\n<p><b>Interpolated (s)</b>: time in unlocalized stretches no longer than \
          <code>max_gap_s</code> (see the conventions), bridged by interpolating the poses on \
          either side. <b>Split (s)</b>: time in longer unlocalized stretches; there the \
          trajectory is cut into pieces, and smoothness is taken over the pieces (it leaves \
          out what happened in between). T and T_adj always count the whole time from the \
          first to the last localized frame.</p>\n";
    let query_warnings: Vec<String> = s
        .queries
        .iter()
        .flat_map(|q| {
            q.warnings
                .iter()
                .map(move |w| format!("{} / {}: {w}", q.phantom, q.query))
        })
        .collect();
    if !query_warnings.is_empty() {
        h += "<ul class=\"warn\">";
        for w in query_warnings {
            h += &format!("<li>{}</li>", esc(&w));
        }
        h += "</ul>\n";
    }
    h
}

/// Every query's trajectory figure in the CT frame (Fig. 4).
fn trajectories_html(s: &Study, dir: &Path) -> Result<String> {
    let mut h = String::new();
    // Trajectories.
    h += "<h2>Trajectories in the CT frame (Fig. 4)</h2>\n";
    for q in &s.queries {
        if let Some(f) = &q.trajectory_figure {
            h += &img(
                dir,
                f,
                &format!(
                    "{} / {} ({}, {})",
                    q.phantom,
                    q.query,
                    q.participant,
                    group_label(&q.group)
                ),
            )?;
        } else {
            h += &format!(
                "<p class=\"warn\">{} / {}: no trajectory figure.</p>\n",
                esc(&q.phantom),
                esc(&q.query)
            );
        }
    }
    Ok(h)
}

/// The conventions of the statistics and the metrics, the study's warnings, the files.
fn conventions_html(s: &Study) -> String {
    let mut h = String::new();
    // Conventions.
    let c = &s.conventions;
    h += "<h2>Conventions</h2>\n<dl>\n";
    for (k, v) in [
        ("Group summaries", &c.summary),
        ("Test", &c.test),
        ("Rank-biserial r", &c.rank_biserial),
        ("Stars", &c.stars),
        ("Box plots", &c.box_plots),
        ("Trajectory figures", &c.trajectory_figures),
    ] {
        h += &format!("<dt>{k}</dt><dd>{}</dd>\n", esc(v));
    }
    for (i, m) in c.metrics.iter().enumerate() {
        let title = if c.metrics.len() > 1 {
            format!("Metrics conventions ({} of {})", i + 1, c.metrics.len())
        } else {
            "Metrics conventions (from metrics.json)".into()
        };
        h += &format!("<dt>{title}</dt><dd><ul>");
        let lowpass = match &m.lowpass {
            Some(f) => format!(
                "{} order {} at {} Hz, {}",
                f.kind, f.order, f.cutoff_hz, f.zero_phase
            ),
            None => "none".into(),
        };
        for (k, v) in [
            ("LDLJ", m.ldlj.clone()),
            ("sign", m.ldlj_sign.clone()),
            ("duration", m.duration.clone()),
            ("path length", m.path_length.clone()),
            ("angular", m.angular.clone()),
            ("derivatives", m.derivatives.clone()),
            (
                "rates and limits",
                format!(
                    "[metrics] resample_hz = {}, max_gap_s = {}, max_speed_mm_s = {}",
                    m.resample_hz, m.max_gap_s, m.max_speed_mm_s
                ),
            ),
            ("low-pass", lowpass),
            ("gaps", m.gaps.clone()),
            ("jumps", m.jumps.clone()),
        ] {
            h += &format!("<li><b>{k}</b>: {}</li>", esc(&v));
        }
        h += "</ul></dd>\n";
    }
    h += "</dl>\n";
    if !s.warnings.is_empty() {
        h += "<h2>Warnings</h2>\n<ul class=\"warn\">";
        for w in &s.warnings {
            h += &format!("<li>{}</li>", esc(w));
        }
        h += "</ul>\n";
    }
    h += "<h2>Files</h2>\n<p><code>study.json</code>, <code>metrics.csv</code>, \
          <code>table2.md</code> and <code>figures/</code> (PNG and SVG) next to this page.</p>\n\
          </body></html>\n";
    h
}

pub fn html(s: &Study, dir: &Path) -> Result<String> {
    let mut h = head_html(s);
    h += &trust_html(s);
    h += &table2_html(s);
    h += &box_plots_html(dir)?;
    h += &queries_html(s);
    h += &calyces_html(s);
    h += &trajectories_html(s, dir)?;
    h += &views_html(s);
    h += &conventions_html(s);
    Ok(h)
}
