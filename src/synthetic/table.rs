//! `table.md`: per condition, the mean and the median of every metric per method over the
//! objects (rows of `results.json` whose metrics exist), laid out like the paper's Table I,
//! then the paper's own GSO numbers (`shared/reference/evaluation.md`) as a reference block.

use serde_json::Value;

/// The metric columns: (key in a `results.json` row, column title).
pub const COLUMNS: [(&str, &str); 6] = [
    ("cd_l1", "CD-L1"),
    ("cd_l2", "CD-L2"),
    ("f_001", "F@0.01"),
    ("f_002", "F@0.02"),
    ("f_005", "F@0.05"),
    ("contact_mean", "contact dist."),
];

/// The paper's Table I (GSO, 200 objects, visible-part-based condition, means):
/// (method, CD, F@0.01, F@0.02, F@0.05, contact distance).
pub const PAPER: [(&str, [f64; 5]); 4] = [
    ("unguided (Amodal3R)", [0.0475, 0.330, 0.585, 0.868, 0.0213]),
    ("voxel guidance", [0.0473, 0.327, 0.583, 0.868, 0.0207]),
    ("latent guidance", [0.0467, 0.326, 0.584, 0.871, 0.0185]),
    ("feature guidance", [0.0430, 0.345, 0.613, 0.892, 0.0179]),
];

/// Mean of `v` (NaN when empty).
pub fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

/// Median of `v` (the mean of the middle two for an even count; NaN when empty).
pub fn median(v: &[f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    let n = s.len();
    if n % 2 == 1 {
        s[n / 2]
    } else {
        0.5 * (s[n / 2 - 1] + s[n / 2])
    }
}

/// The values of `key` over the rows of (`method`, `condition`) that have it.
pub fn column(rows: &[Value], method: &str, condition: &str, key: &str) -> Vec<f64> {
    rows.iter()
        .filter(|r| r["method"] == method && r["condition"] == condition)
        .filter_map(|r| r[key].as_f64())
        .collect()
}

fn fmt(x: f64) -> String {
    if x.is_finite() {
        format!("{x:.6}")
    } else {
        "–".to_string()
    }
}

/// The whole `table.md`. `methods` and `conditions` in output order; `notes` are printed under
/// the title.
pub fn table_md(rows: &[Value], methods: &[&str], conditions: &[&str], notes: &[String]) -> String {
    let mut s = String::from("# Synthetic experiment (the paper's Table I protocol)\n\n");
    for n in notes {
        s.push_str(&format!("- {n}\n"));
    }
    s.push('\n');
    let header = {
        let mut h = String::from("| method | n |");
        let mut sep = String::from("| --- | --- |");
        for (_, t) in COLUMNS {
            h.push_str(&format!(" {t} |"));
            sep.push_str(" --- |");
        }
        format!("{h}\n{sep}\n")
    };
    for c in conditions {
        for (stat, f) in [("mean", mean as fn(&[f64]) -> f64), ("median", median)] {
            s.push_str(&format!("## condition {c} — {stat}\n\n{header}"));
            for m in methods {
                let n = column(rows, m, c, "cd_l1").len();
                s.push_str(&format!("| {m} | {n} |"));
                for (k, _) in COLUMNS {
                    s.push_str(&format!(" {} |", fmt(f(&column(rows, m, c, k)))));
                }
                s.push('\n');
            }
            s.push('\n');
        }
    }
    s.push_str(
        "## reference — the paper's Table I (GSO, 200 objects, visible-part-based, means; CD = CD-L1)\n\n\
         | method | CD | F@0.01 | F@0.02 | F@0.05 | contact dist. |\n| --- | --- | --- | --- | --- | --- |\n",
    );
    for (m, v) in PAPER {
        s.push_str(&format!(
            "| {m} | {:.4} | {:.3} | {:.3} | {:.3} | {:.4} |\n",
            v[0], v[1], v[2], v[3], v[4]
        ));
    }
    s
}
