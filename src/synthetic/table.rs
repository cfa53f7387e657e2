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

/// Mean and standard error of the mean of `v` (`(NaN, NaN)` when empty; s.e. NaN for one value).
pub fn mean_se(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = mean(v);
    if v.len() < 2 {
        return (m, f64::NAN);
    }
    let var = v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1.0);
    (m, (var / n).sqrt())
}

/// CD-L1 of `method` under `condition` per (object index, seed) over pooled rows (rows without
/// a `seed` count as seed 0).
fn cd_by_pair(
    rows: &[Value],
    method: &str,
    condition: &str,
) -> std::collections::BTreeMap<(u64, u64), f64> {
    rows.iter()
        .filter(|r| r["method"] == method && r["condition"] == condition)
        .filter_map(|r| {
            let key = (r["object_index"].as_u64()?, r["seed"].as_u64().unwrap_or(0));
            Some((key, r["cd_l1"].as_f64()?))
        })
        .collect()
}

/// The part of a pooled `table.md` (`bench synthetic --seeds`) that the one-seed table has not:
/// per condition, each method's mean CD-L1 per seed, the mean over seeds with its standard error
/// (over objects × seeds), and each method's **paired** difference of CD-L1 to the first method
/// (over the (object, seed) pairs both have; mean ± standard error and in per cent of the first
/// method's mean on those pairs): the seed-to-seed spread of one method is several times the
/// difference between two, the paired difference is what tells them apart.
pub fn seeds_md(rows: &[Value], methods: &[&str], conditions: &[&str], seeds: &[u64]) -> String {
    let mut s = String::new();
    for c in conditions {
        s.push_str(&format!("## condition {c} — CD-L1 per seed\n\n| method |"));
        for sd in seeds {
            s.push_str(&format!(" seed {sd} |"));
        }
        s.push_str(" mean ± s.e. | paired difference to ");
        s.push_str(methods.first().copied().unwrap_or("–"));
        s.push_str(" |\n| --- |");
        for _ in seeds {
            s.push_str(" --- |");
        }
        s.push_str(" --- | --- |\n");
        let first = methods.first().map(|m| cd_by_pair(rows, m, c));
        for m in methods {
            let by = cd_by_pair(rows, m, c);
            s.push_str(&format!("| {m} |"));
            for sd in seeds {
                let v: Vec<f64> = by
                    .iter()
                    .filter(|((_, k), _)| k == sd)
                    .map(|(_, &x)| x)
                    .collect();
                s.push_str(&format!(" {} |", fmt(mean(&v))));
            }
            let all: Vec<f64> = by.values().copied().collect();
            let (mu, se) = mean_se(&all);
            s.push_str(&format!(" {} ± {} |", fmt(mu), fmt(se)));
            let paired = first.as_ref().and_then(|f| {
                let (d, base): (Vec<f64>, Vec<f64>) = by
                    .iter()
                    .filter_map(|(k, &x)| f.get(k).map(|&b| (x - b, b)))
                    .unzip();
                (!d.is_empty()).then(|| (mean_se(&d), mean(&base), d.len()))
            });
            match paired {
                Some(((dm, dse), base, n)) if Some(*m) != methods.first().copied() => {
                    s.push_str(&format!(
                        " {:+.6} ± {} ({:+.1} %, {n} pairs) |\n",
                        dm,
                        fmt(dse),
                        100.0 * dm / base
                    ));
                }
                _ => s.push_str(" – |\n"),
            }
        }
        s.push('\n');
    }
    s
}
