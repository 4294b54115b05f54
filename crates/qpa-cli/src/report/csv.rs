//! Reading the numeric CSV logs `csvlog` writes: a header line, then rows of numbers where an empty field
//! is a missing value. Every error names the file and the 1-based line. Quoted fields are not supported
//! (the logs never write them).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};

#[derive(Debug, Clone)]
pub struct CsvRow {
    /// 1-based line number in the file.
    pub line: usize,
    /// One value per header column; `None` for an empty field.
    pub values: Vec<Option<f64>>,
}

#[derive(Debug, Clone)]
pub struct CsvTable {
    pub path: PathBuf,
    pub header: Vec<String>,
    pub rows: Vec<CsvRow>,
}

/// Read a whole log. A row with the wrong number of fields or a field that is not a number is an error
/// `<path>:<line>: …`. Blank lines are skipped.
pub fn read_csv(path: &Path) -> Result<CsvTable> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    parse_csv(&text, path)
}

/// [`read_csv`] on text already read; `path` only names the source in errors.
pub fn parse_csv(text: &str, path: &Path) -> Result<CsvTable> {
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l.trim_end_matches('\r')));
    let Some((_, head)) = lines.next().filter(|(_, l)| !l.trim().is_empty()) else {
        bail!("{}:1: no header line", path.display());
    };
    let header: Vec<String> = head.split(',').map(|s| s.trim().to_string()).collect();
    if let Some(i) = header.iter().position(|h| h.is_empty()) {
        bail!("{}:1: column {} of the header has no name", path.display(), i + 1);
    }
    let mut rows = Vec::new();
    for (line, l) in lines {
        if l.trim().is_empty() {
            continue;
        }
        let fields: Vec<&str> = l.split(',').collect();
        if fields.len() != header.len() {
            bail!("{}:{line}: {} fields, the header has {}", path.display(), fields.len(), header.len());
        }
        let mut values = Vec::with_capacity(fields.len());
        for (f, name) in fields.iter().zip(&header) {
            let f = f.trim();
            values.push(if f.is_empty() {
                None
            } else {
                Some(f.parse::<f64>().map_err(|_| anyhow::anyhow!("{}:{line}: `{name}` = `{f}` is not a number", path.display()))?)
            });
        }
        rows.push(CsvRow { line, values });
    }
    Ok(CsvTable { path: path.to_path_buf(), header, rows })
}

impl CsvTable {
    /// Index of column `name`, or an error naming the file and its header.
    pub fn column(&self, name: &str) -> Result<usize> {
        self.header
            .iter()
            .position(|h| h == name)
            .with_context(|| format!("{}:1: no column `{name}` (header: {})", self.path.display(), self.header.join(",")))
    }

    /// The values of columns `cols` in every row; an empty field there is an error naming its line.
    pub fn rows_with(&self, cols: &[usize]) -> Result<Vec<Vec<f64>>> {
        self.rows
            .iter()
            .map(|r| {
                cols.iter()
                    .map(|&c| r.values[c].with_context(|| format!("{}:{}: `{}` is empty", self.path.display(), r.line, self.header[c])))
                    .collect()
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn empty_fields_are_missing_values() {
        let t = parse_csv("a,b\n1,\n,2.5\n", Path::new("x.csv")).unwrap();
        assert_eq!(t.rows[0].values, vec![Some(1.0), None]);
        assert_eq!(t.rows[1].values, vec![None, Some(2.5)]);
        assert_eq!(t.rows[1].line, 3);
    }

    #[test]
    fn a_short_row_is_named_by_file_and_line() {
        let e = parse_csv("a,b\n1,2\n\n3\n", Path::new("d/eval.csv")).unwrap_err().to_string();
        assert_eq!(e, "d/eval.csv:4: 1 fields, the header has 2");
    }

    #[test]
    fn a_non_number_is_named_with_its_column() {
        let e = parse_csv("step,ret\n1,x1\n", Path::new("e.csv")).unwrap_err().to_string();
        assert_eq!(e, "e.csv:2: `ret` = `x1` is not a number");
    }

    #[test]
    fn a_required_empty_field_and_a_missing_column_are_errors() {
        let t = parse_csv("step,ret\n1,\n", Path::new("e.csv")).unwrap();
        assert_eq!(t.rows_with(&[0, 1]).unwrap_err().to_string(), "e.csv:2: `ret` is empty");
        assert!(t.column("loss").unwrap_err().to_string().starts_with("e.csv:1: no column `loss`"));
        assert!(parse_csv("", Path::new("e.csv")).is_err());
    }
}
