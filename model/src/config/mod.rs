//! The run configuration: every number of SPEC.md in one place, with the
//! SPEC's value as its default.
//!
//! A config file is TOML. Loading rejects unknown keys (a typo must not
//! silently fall back to a default) and validates every value, naming the
//! offending field in the error. It lives here, in the crate both the
//! actors and the learner build on, one file per TOML section.

use std::path::Path;

use serde::{Deserialize, Serialize};

mod apf;
mod checks;
mod fam;
mod model;
mod ppo;
mod reward;
mod run;
mod validation;
mod world;

pub use apf::ApfConfig;
pub use checks::check_obstacle_count;
pub use fam::FamConfig;
pub use model::{ActionSquash, Activation, ModelConfig, ModelKind, NodeFrame, Readout};
pub use ppo::PpoConfig;
pub use reward::RewardConfig;
pub use run::RunConfig;
pub use validation::ValidationConfig;
pub use world::WorldConfig;

use checks::invalid;

/// Why a configuration was refused.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config {path}: {error}")]
    Io {
        /// The file.
        path: String,
        /// The OS error (in the message, so not also a `source`).
        error: std::io::Error,
    },
    /// The TOML is malformed, has an unknown key or a value of the wrong type.
    #[error("invalid config {path}: {message}")]
    Parse {
        /// The file.
        path: String,
        /// toml's message, which names the key and the line.
        message: String,
    },
    /// A value is outside its allowed range.
    #[error("invalid config: `{field}` {problem}")]
    Invalid {
        /// The dotted path of the field, e.g. `world.obstacle_radius`.
        field: &'static str,
        /// What is wrong with it.
        problem: String,
    },
}

/// The whole configuration of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// The world and its episodes (SPEC sections 1-4).
    pub world: WorldConfig,
    /// The reward (SPEC section 5).
    pub reward: RewardConfig,
    /// The fuzzy attention (SPEC section 6).
    pub fam: FamConfig,
    /// The artificial potential field baseline (SPEC section 10).
    pub apf: ApfConfig,
    /// The policy network (SPEC section 7).
    pub model: ModelConfig,
    /// PPO (SPEC section 8).
    pub ppo: PpoConfig,
    /// The run: seed and bookkeeping.
    pub run: RunConfig,
    /// Validation during training (an observer: the training is the same
    /// with it on or off).
    pub validation: ValidationConfig,
}

impl Config {
    /// Reads, parses and validates a TOML config file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|error| ConfigError::Io {
            path: path.display().to_string(),
            error,
        })?;
        Self::from_toml(&text).map_err(|e| match e {
            ConfigError::Parse { message, .. } => ConfigError::Parse {
                path: path.display().to_string(),
                message,
            },
            other => other,
        })
    }

    /// Parses and validates TOML text.
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let config: Config = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: "<text>".into(),
            message: e.to_string(),
        })?;
        config.validate()?;
        Ok(config)
    }

    /// The resolved config as TOML, as written at the start of every run.
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("a Config always serialises")
    }

    /// A line that says which config a command resolved from `path`: how
    /// many values the file sets, or that it sets none (an empty file is the
    /// SPEC's defaults, which is worth saying).
    pub fn describe_file(path: &Path) -> String {
        fn leaves(v: &toml::Value) -> usize {
            match v {
                toml::Value::Table(t) => t.values().map(leaves).sum(),
                _ => 1,
            }
        }
        let set = std::fs::read_to_string(path)
            .ok()
            .and_then(|t| t.parse::<toml::Table>().ok())
            .map_or(0, |t| t.values().map(leaves).sum());
        match set {
            0 => format!(
                "{} (it sets no value: every value is the SPEC default)",
                path.display()
            ),
            1 => format!("{} (1 value set, the others the SPEC defaults)", path.display()),
            n => format!(
                "{} ({n} values set, the others the SPEC defaults)",
                path.display()
            ),
        }
    }

    /// The dotted name of the first field in which `self` and `other`
    /// differ (`ppo.gamma`, say), or `None` when they are equal.
    pub fn first_difference(&self, other: &Config) -> Option<String> {
        fn walk(prefix: &str, a: &toml::Value, b: &toml::Value) -> Option<String> {
            match (a, b) {
                (toml::Value::Table(ta), toml::Value::Table(tb)) => {
                    let mut keys: Vec<&String> = ta.keys().chain(tb.keys()).collect();
                    keys.sort();
                    keys.dedup();
                    keys.into_iter().find_map(|k| {
                        let name = if prefix.is_empty() {
                            k.clone()
                        } else {
                            format!("{prefix}.{k}")
                        };
                        match (ta.get(k), tb.get(k)) {
                            (Some(x), Some(y)) => walk(&name, x, y),
                            _ => Some(name),
                        }
                    })
                }
                _ => (a != b).then(|| prefix.to_string()),
            }
        }
        let value = |c: &Config| toml::Value::try_from(c).expect("a Config always serialises");
        walk("", &value(self), &value(other))
    }

    /// The resolved value of a dotted field (`ppo.iterations`, or a whole
    /// table such as `ppo`) as TOML text, so that scripts read a recipe's
    /// values, defaults included, from the one place that defines them.
    pub fn value_at(&self, field: &str) -> Result<String, String> {
        // Through the written TOML, so that an f32 reads as it is written
        // (`2.2`), not widened to f64 (`2.200000047683716`).
        let table: toml::Table = self.to_toml().parse().expect("a Config's TOML parses");
        let mut value = toml::Value::Table(table);
        for (depth, key) in field.split('.').enumerate() {
            let toml::Value::Table(mut table) = value else {
                let parent = field.split('.').take(depth).collect::<Vec<_>>().join(".");
                return Err(format!(
                    "`{parent}` is a value, not a table, so `{field}` names nothing"
                ));
            };
            value = table.remove(key).ok_or_else(|| {
                let mut keys: Vec<&String> = table.keys().collect();
                keys.sort();
                let keys: Vec<&str> = keys.into_iter().map(String::as_str).collect();
                format!(
                    "no field `{field}` in the config (`{key}` is none of: {})",
                    keys.join(", ")
                )
            })?;
        }
        Ok(match value {
            toml::Value::Table(table) => toml::to_string_pretty(&table).expect("a table serialises"),
            toml::Value::String(s) => s,
            other => other.to_string(),
        })
    }

    /// Checks every section, then what one section asks of another.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.world.validate()?;
        self.reward.validate()?;
        self.fam.validate()?;
        self.apf.validate()?;
        self.model.validate()?;
        self.ppo.validate()?;
        self.run.validate()?;
        self.validation.validate()?;
        let w = &self.world;
        if self.model.kind == ModelKind::Mlp {
            // The MLP baseline takes one obstacle count only.
            if !w.mixed_obstacles.is_empty() {
                return invalid(
                    "world.mixed_obstacles",
                    "must be empty for the MLP baseline (it takes one obstacle count only)",
                );
            }
            if self.model.mlp_obstacles != w.obstacles {
                return invalid(
                    "model.mlp_obstacles",
                    format!(
                        "must equal world.obstacles ({}) for the MLP baseline, got {}",
                        w.obstacles, self.model.mlp_obstacles
                    ),
                );
            }
            let v = &self.validation;
            if v.every > 0 && v.obstacles != w.obstacles {
                return invalid(
                    "validation.obstacles",
                    format!(
                        "must equal world.obstacles ({}) for the MLP baseline, got {}",
                        w.obstacles, v.obstacles
                    ),
                );
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_dotted_field_reads_its_resolved_value_and_a_wrong_one_is_named() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/reliable.toml");
        let reliable = Config::load(&path).expect("configs/reliable.toml loads");
        assert_eq!(
            reliable.value_at("ppo.iterations"),
            Ok(reliable.ppo.iterations.to_string())
        );
        let spec = Config::default();
        assert_eq!(
            spec.value_at("ppo.iterations"),
            Ok(spec.ppo.iterations.to_string())
        );
        assert_ne!(
            reliable.ppo.iterations, spec.ppo.iterations,
            "the recipe sets its own"
        );
        // Strings without their quotes, a table as TOML.
        assert_eq!(spec.value_at("model.kind").as_deref(), Ok("fam-hgnn"));
        assert_eq!(
            spec.value_at("world.map_limit"),
            Ok(spec.world.map_limit.to_string())
        );
        let ppo = spec.value_at("ppo").expect("a table");
        assert!(
            ppo.lines()
                .any(|l| l == format!("iterations = {}", spec.ppo.iterations)),
            "{ppo}"
        );
        let unknown = spec.value_at("ppo.iteration").unwrap_err();
        assert!(
            unknown.contains("`ppo.iteration`") && unknown.contains("iterations"),
            "{unknown}"
        );
        let too_deep = spec.value_at("ppo.iterations.x").unwrap_err();
        assert!(too_deep.contains("`ppo.iterations` is a value"), "{too_deep}");
    }

    #[test]
    fn the_committed_paper_config_is_the_default() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/paper.toml");
        let loaded = Config::load(&path).expect("configs/paper.toml loads");
        assert_eq!(loaded, Config::default());
    }

    #[test]
    fn every_committed_config_loads_and_only_paper_toml_is_the_default() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
        let mut names = Vec::new();
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                let loaded = Config::load(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                let name = path.file_name().unwrap().to_string_lossy().into_owned();
                // A recipe of its own is not the paper's config by accident.
                assert_eq!(loaded == Config::default(), name == "paper.toml", "{name}");
                names.push(name);
            }
        }
        assert!(names.len() >= 3, "configs/ holds {names:?}");
    }

    #[test]
    fn defaults_are_the_spec() {
        let c = Config::default();
        assert!((c.world.dt() - 1.0 / 240.0).abs() < 1e-9);
        assert!((c.world.max_speed() - 1.0725).abs() < 1e-6);
        assert!((c.world.collision_distance() - 0.27).abs() < 1e-6);
        assert!((c.world.reach_distance() - 0.15).abs() < 1e-6);
        c.validate().unwrap();
    }

    #[test]
    fn an_unknown_key_is_refused_by_name() {
        let err = Config::from_toml("[world]\nobstacle_radiuss = 0.2\n").unwrap_err();
        assert!(err.to_string().contains("obstacle_radiuss"), "{err}");
        let err = Config::from_toml("[wrold]\n").unwrap_err();
        assert!(err.to_string().contains("wrold"), "{err}");
    }

    #[test]
    fn a_negative_radius_is_refused_by_name() {
        let err = Config::from_toml("[world]\nobstacle_radius = -0.17\n").unwrap_err();
        assert!(err.to_string().contains("world.obstacle_radius"), "{err}");
        assert!(err.to_string().contains("positive"), "{err}");
    }

    #[test]
    fn too_many_gradient_threads_are_refused_by_name() {
        let err = Config::from_toml("[ppo]\nthreads = 100000\n").unwrap_err();
        assert!(err.to_string().contains("ppo.threads"), "{err}");
        assert!(err.to_string().contains("256"), "{err}");
        let one_per_core = Config::from_toml("[ppo]\nthreads = 0\n").unwrap();
        assert!(one_per_core.ppo.gradient_threads() >= 1);
        assert_eq!(
            Config::from_toml("[ppo]\nthreads = 3\n")
                .unwrap()
                .ppo
                .gradient_threads(),
            3
        );
    }

    #[test]
    fn a_zero_action_repeat_is_refused_by_name() {
        let err = Config::from_toml("[world]\naction_repeat = 0\n").unwrap_err();
        assert!(err.to_string().contains("world.action_repeat"), "{err}");
        assert_eq!(
            Config::default().world.action_repeat,
            1,
            "the paper acts on every step"
        );
        let c = Config::from_toml("[world]\naction_repeat = 4\n").unwrap();
        assert_eq!(c.world.action_repeat, 4);
    }

    #[test]
    fn too_many_obstacles_are_refused_by_name() {
        let err = Config::from_toml("[world]\nobstacles = 17\n").unwrap_err();
        assert!(err.to_string().contains("world.obstacles"), "{err}");
        assert!(err.to_string().contains("16"), "{err}");
        assert!(Config::from_toml("[world]\nobstacles = 0\n").is_err());
        assert!(Config::from_toml("[world]\nobstacles = 16\n").is_ok());
    }

    #[test]
    fn mixed_obstacle_counts_are_checked_by_name_and_drawn_within_the_range() {
        for bad in ["[0, 5]", "[5, 3]", "[3, 17]", "[4]", "[1, 2, 3]"] {
            let err = Config::from_toml(&format!("[world]\nmixed_obstacles = {bad}\n")).unwrap_err();
            assert!(err.to_string().contains("world.mixed_obstacles"), "{bad}: {err}");
        }
        let c = Config::from_toml("[world]\nmixed_obstacles = [3, 13]\n").unwrap();
        assert_eq!(c.world.max_obstacles(), 13);
        let drawn: std::collections::BTreeSet<usize> =
            (0..2000).map(|s| c.world.obstacles_of_episode(s)).collect();
        assert_eq!(
            drawn,
            (3..=13).collect(),
            "every count of the range, none outside"
        );
        assert_eq!(Config::default().world.obstacles_of_episode(9), 7);
        let err =
            Config::from_toml("[world]\nmixed_obstacles = [3, 13]\n[model]\nkind = \"mlp\"\n").unwrap_err();
        assert!(err.to_string().contains("world.mixed_obstacles"), "{err}");
        let err = Config::from_toml("[world]\nobstacles = 5\n[model]\nkind = \"mlp\"\n").unwrap_err();
        assert!(err.to_string().contains("model.mlp_obstacles"), "{err}");
        let err = Config::from_toml("[model]\nkind = \"mlp\"\nreadout = \"mean\"\n").unwrap_err();
        assert!(err.to_string().contains("model.readout"), "{err}");
        let c = Config::from_toml("[model]\nmodel = \"gat\"\nreadout = \"robot-target\"\n").unwrap();
        assert_eq!(c.model.kind, ModelKind::Gat);
    }

    #[test]
    fn ppo_and_model_values_are_checked() {
        let err = Config::from_toml("[ppo]\nminibatch_size = 100000\n").unwrap_err();
        assert!(err.to_string().contains("ppo.minibatch_size"), "{err}");
        for bad in ["1.0", "-0.1"] {
            let err = Config::from_toml(&format!("[ppo]\nema_decay = {bad}\n")).unwrap_err();
            assert!(err.to_string().contains("ppo.ema_decay"), "{err}");
        }
        let err = Config::from_toml("[ppo]\ngamma = 1.5\n").unwrap_err();
        assert!(err.to_string().contains("ppo.gamma"), "{err}");
        let err = Config::from_toml("[model]\ngnn_sizes = []\n").unwrap_err();
        assert!(err.to_string().contains("model.gnn_sizes"), "{err}");
        let err = Config::from_toml("[model]\nkind = \"transformer\"\n").unwrap_err();
        assert!(err.to_string().contains("transformer"), "{err}");
        assert_eq!(Config::default().ppo.batch_size(), 81_920);
        let err = Config::from_toml("[validation]\nobstacles = 40\n").unwrap_err();
        assert!(err.to_string().contains("validation.obstacles"), "{err}");
        let err = Config::from_toml("[validation]\nepisodes = 0\n").unwrap_err();
        assert!(err.to_string().contains("validation.episodes"), "{err}");
        let mlp_at_5 = "[world]\nobstacles = 5\n[model]\nkind = \"mlp\"\nmlp_obstacles = 5\n";
        let err = Config::from_toml(mlp_at_5).unwrap_err();
        assert!(err.to_string().contains("validation.obstacles"), "{err}");
        assert!(Config::from_toml(&format!("{mlp_at_5}[validation]\nevery = 0\n")).is_ok());
        assert_eq!(
            Config::default().model.frame,
            NodeFrame::World,
            "the SPEC's world frame"
        );
        let robot = Config::from_toml("[model]\nframe = \"robot\"\n").unwrap();
        assert_eq!(robot.model.frame, NodeFrame::Robot);
        let both = "[model]\nframe = \"robot\"\nnormalize_observations = true\n";
        let err = Config::from_toml(both).unwrap_err();
        assert!(err.to_string().contains("model.frame"), "{err}");
    }

    #[test]
    fn a_wrong_type_is_refused_by_name() {
        let err = Config::from_toml("[world]\nmax_steps = \"long\"\n").unwrap_err();
        assert!(err.to_string().contains("max_steps"), "{err}");
    }

    #[test]
    fn a_missing_file_is_named_once_and_an_empty_one_described() {
        let err = format!(
            "{:#}",
            anyhow::Error::new(Config::load(Path::new("/nonexistent/x.toml")).unwrap_err())
        );
        assert_eq!(err.matches("No such file").count(), 1, "{err}");
        let dir = std::env::temp_dir().join(format!("config-describe-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let empty = dir.join("empty.toml");
        std::fs::write(&empty, "").unwrap();
        assert_eq!(Config::load(&empty).unwrap(), Config::default());
        assert!(Config::describe_file(&empty).contains("sets no value"));
        let two = dir.join("two.toml");
        std::fs::write(&two, "[world]\nobstacles = 5\n[run]\nseed = 3\n").unwrap();
        assert!(
            Config::describe_file(&two).contains("2 values set"),
            "{}",
            Config::describe_file(&two)
        );
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn the_first_difference_is_named_by_its_field() {
        let a = Config::default();
        let mut b = a.clone();
        assert_eq!(a.first_difference(&b), None);
        b.ppo.gamma = 0.995;
        assert_eq!(a.first_difference(&b).as_deref(), Some("ppo.gamma"));
        b.world.obstacles = 5;
        assert_eq!(
            a.first_difference(&b).as_deref(),
            Some("ppo.gamma"),
            "sections in name order"
        );
        b.ppo.gamma = a.ppo.gamma;
        assert_eq!(b.first_difference(&a).as_deref(), Some("world.obstacles"));
    }

    #[test]
    fn the_resolved_config_round_trips() {
        let mut c = Config::default();
        c.world.obstacles = 11;
        c.reward.avoiding_coef = 0.5;
        assert_eq!(Config::from_toml(&c.to_toml()).unwrap(), c);
    }
}
