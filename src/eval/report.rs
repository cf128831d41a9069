//! Per-image rows → overall and per-action means, the terminal table and the JSON report.
//! Key names match the Python toolchain's `sea.eval` so the two can be compared directly.

use std::collections::BTreeMap;

use serde::Serialize;

/// Every averaged quantity, in `sea.eval.KEYS`'s order: KLD / SIM / NSS of the maps of the
/// top-1 prediction, of the ground-truth pair (`--gt-intent`), of the best pair given the
/// ground-truth action (`--intent action`), of the uniform and centre baselines and of the
/// object-mask and part-mask oracles (where the dataset has them); part discrimination
/// (where it has `parts.json`); caption hit rates.
pub const KEYS: [&str; 26] = [
    "top1_KLD",
    "top1_SIM",
    "top1_NSS",
    "gt_KLD",
    "gt_SIM",
    "gt_NSS",
    "action_KLD",
    "action_SIM",
    "action_NSS",
    "uniform_KLD",
    "uniform_SIM",
    "uniform_NSS",
    "centre_KLD",
    "centre_SIM",
    "centre_NSS",
    "object_mask_KLD",
    "object_mask_SIM",
    "object_mask_NSS",
    "part_mask_KLD",
    "part_mask_SIM",
    "part_mask_NSS",
    "part_discrimination",
    "T_a@1",
    "T_a@5",
    "T_o@1",
    "T_o@5",
];

/// One scored image.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub image: String,
    pub action: String,
    pub object: String,
    pub pred_action: String,
    pub pred_object: String,
    /// The model's top-1 caption.
    pub caption: String,
    /// The dataset's reference captions (SEA captions file), when it has them.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub reference_captions: Vec<String>,
    /// Metric values by key (see [`KEYS`]); hits are 0 or 1.
    #[serde(flatten)]
    pub scores: BTreeMap<&'static str, f64>,
}

/// Means of [`KEYS`] over a group of rows (`None` where no row has the key).
pub type Means = BTreeMap<&'static str, Option<f64>>;

fn means(rows: &[&Row]) -> Means {
    KEYS.iter()
        .map(|&k| {
            let vals: Vec<f64> = rows
                .iter()
                .filter_map(|r| r.scores.get(k).copied())
                .collect();
            let mean = (!vals.is_empty()).then(|| vals.iter().sum::<f64>() / vals.len() as f64);
            (k, mean)
        })
        .collect()
}

/// Means of one action's images.
#[derive(Debug, Serialize)]
pub struct Group {
    pub images: usize,
    #[serde(flatten)]
    pub means: Means,
}

/// The whole evaluation, as `--json` prints it.
#[derive(Debug, Serialize)]
pub struct Report {
    #[serde(flatten)]
    pub head: ReportHead,
    /// Images scored (those with a GT map).
    pub images: usize,
    pub overall: Means,
    pub per_action: BTreeMap<String, Group>,
    pub rows: Vec<Row>,
}

impl Report {
    /// Aggregates `rows`; the other fields describe the run.
    pub fn new(head: ReportHead, rows: Vec<Row>) -> Report {
        let all: Vec<&Row> = rows.iter().collect();
        let mut by_action: BTreeMap<String, Vec<&Row>> = BTreeMap::new();
        for r in &rows {
            by_action.entry(r.action.clone()).or_default().push(r);
        }
        let per_action = by_action
            .into_iter()
            .map(|(a, rs)| {
                let g = Group {
                    images: rs.len(),
                    means: means(&rs),
                };
                (a, g)
            })
            .collect();
        Report {
            head,
            images: rows.len(),
            overall: means(&all),
            per_action,
            rows,
        }
    }

    /// The summary table for the terminal.
    pub fn table(&self) -> String {
        let o = &self.overall;
        let get = |k: &str| o.get(k).copied().flatten();
        let pct = |k: &str| get(k).map_or("-".into(), |v| format!("{:.1}", 100.0 * v));
        let h = &self.head;
        let mut out = format!(
            "{} split: {} images scored, {} without GT ({}) in {:.1} s\nbundle {} {} ({})\n{}\n\n",
            h.split,
            self.images,
            h.unscored,
            h.data,
            h.seconds,
            h.model,
            h.version,
            h.vision_file,
            h.protocol
        );
        out += &format!("{:<22}{:>8}{:>8}{:>8}\n", "map", "KLD↓", "SIM↑", "NSS↑");
        for (label, p) in [
            ("top-1 prediction", "top1"),
            ("ground-truth pair", "gt"),
            ("best pair of GT action", "action"),
            ("uniform", "uniform"),
            ("centre Gaussian", "centre"),
            ("object mask (oracle)", "object_mask"),
            ("part mask (oracle)", "part_mask"),
        ] {
            if let (Some(k), Some(s), Some(n)) = (
                get(&format!("{p}_KLD")),
                get(&format!("{p}_SIM")),
                get(&format!("{p}_NSS")),
            ) {
                out += &format!("{label:<22}{k:>8.3}{s:>8.3}{n:>8.3}\n");
            }
        }
        if let Some(d) = get("part_discrimination") {
            out += &format!("part discrimination {:.1} % (chance 50 %)\n", 100.0 * d);
        }
        out += &format!(
            "\nT_a@1 {}  T_a@5 {}  T_o@1 {}  T_o@5 {}\n\n",
            pct("T_a@1"),
            pct("T_a@5"),
            pct("T_o@1"),
            pct("T_o@5")
        );
        out += &format!(
            "{:<16}{:>7}{:>8}{:>8}{:>8}{:>8}{:>8}\n",
            "action", "images", "T_a@1", "T_o@1", "KLD↓", "SIM↑", "NSS↑"
        );
        for (a, g) in &self.per_action {
            let m = |k: &str| g.means.get(k).copied().flatten().unwrap_or(f64::NAN);
            out += &format!(
                "{a:<16}{:>7}{:>8.1}{:>8.1}{:>8.3}{:>8.3}{:>8.3}\n",
                g.images,
                100.0 * m("T_a@1"),
                100.0 * m("T_o@1"),
                m("top1_KLD"),
                m("top1_SIM"),
                m("top1_NSS")
            );
        }
        out
    }
}

/// What a report says about its run, besides the rows.
#[derive(Debug, Serialize)]
pub struct ReportHead {
    pub split: String,
    pub data: String,
    pub bundle: String,
    pub model: String,
    pub version: String,
    pub vision_file: String,
    /// Which maps were scored, in words.
    pub protocol: String,
    /// Test images without a GT map (not scored, as the protocol says).
    pub unscored: usize,
    pub seconds: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(action: &str, kld: f64, hit: f64) -> Row {
        let mut r = plain(action, kld, hit);
        r.scores.insert("part_discrimination", hit);
        r
    }

    fn plain(action: &str, kld: f64, hit: f64) -> Row {
        Row {
            image: "x.jpg".into(),
            action: action.into(),
            object: "cup".into(),
            pred_action: action.into(),
            pred_object: "cup".into(),
            caption: String::new(),
            reference_captions: vec![],
            scores: [("top1_KLD", kld), ("T_a@1", hit)].into_iter().collect(),
        }
    }

    #[test]
    fn means_overall_and_per_action() {
        let head = ReportHead {
            split: "Seen".into(),
            data: "d".into(),
            bundle: "b".into(),
            model: "m".into(),
            version: "1".into(),
            vision_file: "vision".into(),
            protocol: "p".into(),
            unscored: 0,
            seconds: 1.0,
        };
        let r = Report::new(
            head,
            vec![
                row("hold", 1.0, 1.0),
                row("hold", 2.0, 0.0),
                row("cut", 4.0, 1.0),
                plain("cut", 4.0, 1.0),
            ],
        );
        assert_eq!(r.overall["top1_KLD"], Some(11.0 / 4.0));
        assert_eq!(r.overall["T_a@1"], Some(3.0 / 4.0));
        assert_eq!(r.overall["gt_KLD"], None);
        // a mean over the rows that have it
        assert_eq!(r.overall["part_discrimination"], Some(2.0 / 3.0));
        assert_eq!(r.per_action["hold"].images, 2);
        assert_eq!(r.per_action["hold"].means["top1_KLD"], Some(1.5));
        assert_eq!(r.per_action["cut"].means["part_discrimination"], Some(1.0));
        let table = r.table();
        assert!(table.contains("hold"));
        assert!(
            table.contains("part discrimination 66.7 % (chance 50 %)"),
            "{table}"
        );
        assert!(!table.contains("part mask"), "{table}");
        let j = serde_json::to_value(&r).unwrap();
        assert_eq!(j["rows"][2]["top1_KLD"], 4.0);
        assert!(j["rows"][3].get("part_discrimination").is_none());
        assert!(j["overall"]["gt_KLD"].is_null());
        assert_eq!(j["overall"].as_object().unwrap().len(), KEYS.len());
    }
}
