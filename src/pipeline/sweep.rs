//! `[sweep]`: one pipeline file, many variants. Each key of the table is a dotted pipeline key
//! with a list of values; the variants are the cross product of the lists, in file order (the
//! first key varies slowest). A `[[sweep.zip]]` table (repeatable) holds lists of one length
//! that are paired instead: its i-th values go together, as one axis of the product.
//!
//! ```toml
//! [sweep]
//! "train.seed" = [0, 1]
//! "probe.seed" = [0, 1, 2]
//! [[sweep.zip]]
//! "train.weights" = ["paper", "auto"]
//! "train.ramp_steps" = [2000, 500]
//! ```

use anyhow::{Context, Result, bail, ensure};

use crate::stage::PipelineFile;

/// One variant's settings: (dotted key, value), in the sweep's order.
pub type Settings = Vec<(String, toml::Value)>;

/// Sections whose keys cannot be swept, and why.
const UNSWEEPABLE: &[(&str, &str)] = &[
    ("experiment", "it names the experiment's directory, which all variants share"),
    ("sweep", "it is the sweep"),
    ("slurm", "it changes where stages run, not what they compute"),
];

/// The variants of a pipeline file: one with no settings when it has no `[sweep]`.
pub fn variants(file: &PipelineFile) -> Result<Vec<Settings>> {
    let Some(sweep) = file.table.get("sweep") else {
        return Ok(vec![Vec::new()]);
    };
    let at = |key: &str| line_of(file, key).map_or(String::new(), |l| format!(" (line {l})"));
    let sweep = sweep.as_table().with_context(|| format!("`sweep`{}: expected a table", at("sweep")))?;
    // Each axis: its points, each point the (key, value) pairs it sets.
    let mut axes: Vec<(usize, Vec<Settings>)> = Vec::new();
    for (key, value) in sweep {
        if key == "zip" {
            let groups = match value {
                toml::Value::Table(t) => vec![t.clone()],
                toml::Value::Array(a) => a
                    .iter()
                    .map(|g| g.as_table().cloned().context("`sweep.zip`: expected tables ([[sweep.zip]])"))
                    .collect::<Result<_>>()?,
                _ => bail!("`sweep.zip`{}: expected a table of lists ([[sweep.zip]])", at("zip")),
            };
            for group in groups {
                let mut lists = Vec::new();
                for (k, v) in &group {
                    lists.push((k.clone(), list(file, k, v, &at(k))?));
                }
                // The table is sorted by key; the file's order is the one to keep.
                lists.sort_by_key(|(k, _)| line_of(file, k));
                let Some((first, n)) = lists.first().map(|(k, l)| (k.clone(), l.len())) else {
                    bail!("`sweep.zip`{}: an empty group; give it two or more lists of one length", at("zip"));
                };
                for (k, l) in &lists {
                    ensure!(
                        l.len() == n,
                        "sweep key `{k}`{}: {} values, but `{first}` in the same [[sweep.zip]] has {n}: paired \
                         lists must have one length",
                        at(k),
                        l.len()
                    );
                }
                let points = (0..n).map(|i| lists.iter().map(|(k, l)| (k.clone(), l[i].clone())).collect()).collect();
                let line = lists.iter().filter_map(|(k, _)| line_of(file, k)).min().unwrap_or(0);
                axes.push((line, points));
            }
        } else {
            let points = list(file, key, value, &at(key))?.into_iter().map(|v| vec![(key.clone(), v)]).collect();
            axes.push((line_of(file, key).unwrap_or(0), points));
        }
    }
    axes.sort_by_key(|(line, _)| *line);
    let mut out: Vec<Settings> = vec![Vec::new()];
    for (_, points) in &axes {
        out = out.iter().flat_map(|v| points.iter().map(move |p| [v.clone(), p.clone()].concat())).collect();
    }
    Ok(out)
}

/// A sweep key's list of values, checked: a non-empty list, of a key that can be swept and
/// that the pipeline reads (each value is tried on the file).
fn list(file: &PipelineFile, key: &str, value: &toml::Value, at: &str) -> Result<Vec<toml::Value>> {
    let section = key.split('.').next().unwrap_or(key);
    if let Some((_, why)) = UNSWEEPABLE.iter().find(|(s, _)| *s == section) {
        bail!("sweep key `{key}`{at} cannot be swept: {why}");
    }
    ensure!(key.contains('.'), "sweep key `{key}`{at}: expected a dotted key, section.key (e.g. \"train.seed\")");
    ensure!(
        file.table.contains_key(section),
        "sweep key `{key}`{at}: the pipeline has no [{section}] section for it to set"
    );
    let values = value.as_array().with_context(|| format!("sweep key `{key}`{at}: expected a list of values"))?;
    ensure!(!values.is_empty(), "sweep key `{key}`{at}: the list is empty; give it one value or more");
    for v in values {
        let variant = apply(file, &[(key.to_string(), v.clone())])?;
        super::build_stages(&variant)
            .map_err(without_snippet)
            .with_context(|| format!("sweep key `{key}`{at} = {}", show(v)))?;
    }
    Ok(values.clone())
}

/// The pipeline file with `settings` applied and the sweep removed.
pub fn apply(file: &PipelineFile, settings: &[(String, toml::Value)]) -> Result<PipelineFile> {
    let mut table = file.table.clone();
    table.remove("sweep");
    for (key, value) in settings {
        let parts: Vec<&str> = key.split('.').collect();
        let mut t = &mut table;
        for (i, part) in parts[..parts.len() - 1].iter().enumerate() {
            let entry = t.entry(part.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
            t = entry
                .as_table_mut()
                .with_context(|| format!("sweep key `{key}`: `{}` is a value, not a table", parts[..=i].join(".")))?;
        }
        t.insert(parts[parts.len() - 1].to_string(), value.clone());
    }
    let text = toml::to_string(&table)?;
    Ok(PipelineFile { path: file.path.clone(), text, table })
}

/// A value as a label shows it: strings bare, the rest as TOML writes them.
pub fn show(v: &toml::Value) -> String {
    match v {
        toml::Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

/// `key=value,key=value`, for directory names and tables: characters a path or a shell would
/// trip on become '_'.
pub fn label(settings: &[(String, toml::Value)]) -> String {
    let text: Vec<String> = settings.iter().map(|(k, v)| format!("{k}={}", show(v))).collect();
    text.join(",").chars().map(|c| if c.is_ascii_alphanumeric() || "-_.=,+".contains(c) { c } else { '_' }).collect()
}

/// A TOML error on a variant's text without its quoted snippet: that text is generated, so its
/// line numbers would point nowhere in the user's file (the sweep key's line is given instead).
pub fn without_snippet(e: anyhow::Error) -> anyhow::Error {
    let text = e.to_string();
    match text.strip_prefix("TOML parse error at line ") {
        Some(rest) => anyhow::anyhow!(
            "{}",
            rest.lines()
                .skip_while(|l| !l.trim_start().starts_with('|') || !l.contains('^'))
                .skip(1)
                .collect::<Vec<_>>()
                .join("\n")
        ),
        None => e,
    }
}

/// The line (1-based) where a quoted key (`"train.seed" =`) or a sweep section (`[sweep]`,
/// `[[sweep.zip]]`) starts, for messages.
fn line_of(file: &PipelineFile, key: &str) -> Option<usize> {
    let starts = [
        format!("\"{key}\""),
        format!("'{key}'"),
        format!("[[sweep.{key}]]"),
        format!("[sweep.{key}]"),
        format!("[{key}]"),
    ];
    file.text.lines().position(|l| starts.iter().any(|s| l.trim_start().starts_with(s.as_str()))).map(|i| i + 1)
}
