//! The graph file `incise run` launches: each node's kind, its options (the same names as the
//! node subcommand's flags, as a TOML table: checked against that subcommand when the file is
//! read) or its argv (`args`, the shorthand), and whether it is restarted when it dies.
//!
//! ```toml
//! [[node]]
//! kind = "fem"
//! args = ["flap"]          # positional arguments (and any flags, as the command line has them)
//! restart = true
//! [node.options]           # flags by name: --surface-hz 30 --collision cpu
//! surface-hz = 30
//! collision = "cpu"
//! ```

use crate::LaunchError;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The processes a graph can hold: each a subcommand of the one `incise` binary.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NodeKind {
    Devsim,
    Haptic,
    Fem,
    Bridge,
    Record,
    View,
}

impl NodeKind {
    pub const ALL: [NodeKind; 6] = [
        NodeKind::Devsim,
        NodeKind::Haptic,
        NodeKind::Fem,
        NodeKind::Bridge,
        NodeKind::Record,
        NodeKind::View,
    ];

    /// The subcommand that runs it.
    pub fn name(self) -> &'static str {
        match self {
            NodeKind::Devsim => "devsim",
            NodeKind::Haptic => "haptic",
            NodeKind::Fem => "fem",
            NodeKind::Bridge => "bridge",
            NodeKind::Record => "record",
            NodeKind::View => "view",
        }
    }
}

impl std::fmt::Display for NodeKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// One option's value in `[node.options]`: a flag's argument, a switch, or a repeated flag.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum OptionValue {
    Switch(bool),
    Integer(i64),
    Float(f64),
    Text(String),
    List(Vec<OptionValue>),
}

impl OptionValue {
    fn push_argv(&self, flag: &str, out: &mut Vec<String>) -> Result<(), String> {
        match self {
            OptionValue::Switch(true) => out.push(flag.to_string()),
            OptionValue::Switch(false) => {}
            OptionValue::Integer(i) => out.extend([flag.to_string(), i.to_string()]),
            OptionValue::Float(x) => out.extend([flag.to_string(), x.to_string()]),
            OptionValue::Text(s) => out.extend([flag.to_string(), s.clone()]),
            OptionValue::List(v) => {
                for x in v {
                    if matches!(x, OptionValue::List(_)) {
                        return Err("a list of lists: expected values".into());
                    }
                    x.push_argv(flag, out)?;
                }
            }
        }
        Ok(())
    }
}

/// One node of a graph.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NodeSpec {
    pub kind: NodeKind,
    /// What messages call it (default: its kind, numbered when there are several).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// Positional arguments and flags as on the command line.
    #[serde(default)]
    pub args: Vec<String>,
    /// Flags by name (without `--`), after `args`.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub options: BTreeMap<String, OptionValue>,
    /// Start it again when it dies.
    #[serde(default)]
    pub restart: bool,
}

impl NodeSpec {
    pub fn new(kind: NodeKind, args: &[&str]) -> Self {
        Self {
            kind,
            name: None,
            args: args.iter().map(|s| s.to_string()).collect(),
            options: BTreeMap::new(),
            restart: false,
        }
    }

    pub fn restarting(mut self) -> Self {
        self.restart = true;
        self
    }

    /// The node's command line after the subcommand: `args`, then each option as `--key value`.
    pub fn argv(&self) -> Result<Vec<String>, (String, String)> {
        let mut out = self.args.clone();
        for (key, v) in &self.options {
            v.push_argv(&format!("--{key}"), &mut out)
                .map_err(|why| (key.clone(), why))?;
        }
        Ok(out)
    }

    /// The positional arguments (those before the first flag).
    pub fn positional(&self) -> impl Iterator<Item = &str> {
        self.args
            .iter()
            .take_while(|a| !a.starts_with('-'))
            .map(String::as_str)
    }

    /// The value of flag `--key` in `args` or `options` (as text).
    pub fn flag(&self, key: &str) -> Option<String> {
        let flag = format!("--{key}");
        if let Some(i) = self.args.iter().position(|a| *a == flag) {
            return self.args.get(i + 1).cloned();
        }
        match self.options.get(key)? {
            OptionValue::Text(s) => Some(s.clone()),
            OptionValue::Integer(i) => Some(i.to_string()),
            OptionValue::Float(x) => Some(x.to_string()),
            _ => None,
        }
    }
}

/// A graph: its nodes, started in this order (a recorder first), stopped recorders last.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Graph {
    pub node: Vec<NodeSpec>,
}

/// Checks a node's command line against its subcommand (the binary's argument parser): the
/// wrong flag's name and why, if any.
pub type Validate<'a> = &'a dyn Fn(NodeKind, &[String]) -> Result<(), String>;

impl Graph {
    /// Read a graph file; a bad key names the file, the node (its index and kind) and the key.
    pub fn load(path: &Path, validate: Validate<'_>) -> Result<Graph, LaunchError> {
        let text = incise_msgs::limits::read_text(path).map_err(|source| LaunchError::Read {
            path: path.into(),
            source,
        })?;
        Self::parse(&text, path, validate)
    }

    pub fn parse(text: &str, path: &Path, validate: Validate<'_>) -> Result<Graph, LaunchError> {
        let bad = |node: Option<usize>, why: String| LaunchError::Graph {
            path: PathBuf::from(path),
            node,
            why,
        };
        // the nodes one by one, so that an error can say which
        let raw: toml::Table = toml::from_str(text).map_err(|e| bad(None, e.to_string()))?;
        if let Some(k) = raw.keys().find(|k| *k != "node") {
            return Err(bad(
                None,
                format!("unknown key `{k}`: expected [[node]] tables"),
            ));
        }
        let Some(list) = raw.get("node") else {
            return Err(bad(
                None,
                "no [[node]]: a graph needs at least one node".into(),
            ));
        };
        let Some(list) = list.as_array() else {
            return Err(bad(
                None,
                "`node` must be an array of tables ([[node]])".into(),
            ));
        };
        let mut graph = Graph::default();
        for (i, n) in list.iter().enumerate() {
            let spec: NodeSpec = n.clone().try_into().map_err(|e: toml::de::Error| {
                let kinds: Vec<&str> = NodeKind::ALL.iter().map(|k| k.name()).collect();
                bad(
                    Some(i),
                    format!("{} (node kinds: {})", e.message(), kinds.join(", ")),
                )
            })?;
            let argv = spec
                .argv()
                .map_err(|(key, why)| bad(Some(i), format!("[node.options] `{key}`: {why}")))?;
            validate(spec.kind, &argv)
                .map_err(|why| bad(Some(i), format!("`{}`: {why}", spec.kind)))?;
            graph.node.push(spec);
        }
        Ok(graph)
    }

    /// The nodes' display names: their `name`, else their kind (`devsim#2` when several).
    pub fn names(&self) -> Vec<String> {
        self.node
            .iter()
            .enumerate()
            .map(|(i, n)| {
                n.name.clone().unwrap_or_else(|| {
                    let same = self.node.iter().filter(|m| m.kind == n.kind).count();
                    if same > 1 {
                        let k = self.node[..=i].iter().filter(|m| m.kind == n.kind).count();
                        format!("{}#{k}", n.kind)
                    } else {
                        n.kind.to_string()
                    }
                })
            })
            .collect()
    }

    /// The first node of a kind.
    pub fn first(&self, kind: NodeKind) -> Option<&NodeSpec> {
        self.node.iter().find(|n| n.kind == kind)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ok(_: NodeKind, _: &[String]) -> Result<(), String> {
        Ok(())
    }

    #[test]
    fn options_become_flags_after_the_args() {
        let g = Graph::parse(
            "[[node]]\nkind = \"fem\"\nargs = [\"flap\"]\n[node.options]\nsurface-hz = 30\nverbose = true\nquiet = false\nqos = [\"a=1\", \"b=2\"]\n",
            Path::new("g.toml"),
            &ok,
        )
        .unwrap();
        assert_eq!(
            g.node[0].argv().unwrap(),
            [
                "flap",
                "--qos",
                "a=1",
                "--qos",
                "b=2",
                "--surface-hz",
                "30",
                "--verbose"
            ]
        );
        assert_eq!(g.node[0].flag("surface-hz").as_deref(), Some("30"));
        assert_eq!(g.node[0].positional().collect::<Vec<_>>(), ["flap"]);
    }

    #[test]
    fn a_bad_key_names_the_file_the_node_and_the_key() {
        let two = "[[node]]\nkind = \"fem\"\n[[node]]\nkind = \"haptic\"\nrestrat = true\n";
        let e = Graph::parse(two, Path::new("g.toml"), &ok)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("g.toml") && e.contains("node 1") && e.contains("restrat"),
            "{e}"
        );
        let kind = "[[node]]\nkind = \"femm\"\n";
        let e = Graph::parse(kind, Path::new("g.toml"), &ok)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("node 0") && e.contains("femm") && e.contains("devsim, haptic"),
            "{e}"
        );
        // the options are checked by the node's own parser
        let flag = "[[node]]\nkind = \"fem\"\n[node.options]\nsurface-hx = 3\n";
        let check = |_: NodeKind, argv: &[String]| -> Result<(), String> {
            match argv.iter().find(|a| *a == "--surface-hx") {
                Some(a) => Err(format!("unexpected argument `{a}`")),
                None => Ok(()),
            }
        };
        let e = Graph::parse(flag, Path::new("g.toml"), &check)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("node 0") && e.contains("`fem`") && e.contains("--surface-hx"),
            "{e}"
        );
        let e = Graph::parse("", Path::new("g.toml"), &ok)
            .unwrap_err()
            .to_string();
        assert!(e.contains("no [[node]]"), "{e}");
    }

    #[test]
    fn names_number_repeated_kinds() {
        let g = Graph {
            node: vec![
                NodeSpec::new(NodeKind::Fem, &[]),
                NodeSpec::new(NodeKind::Devsim, &[]),
                NodeSpec::new(NodeKind::Devsim, &[]),
            ],
        };
        assert_eq!(g.names(), ["fem", "devsim#1", "devsim#2"]);
    }
}
