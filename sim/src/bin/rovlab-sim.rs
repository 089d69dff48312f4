//! `rovlab-sim`: print presets, run a scenario, print Table 1.

use std::process::ExitCode;

use clap::{Parser, Subcommand, ValueEnum};
use rovlab_sim::experiment::table::{Units, comparison_table};
use rovlab_sim::{Outcome, experiment::presets, parse_scenario};

#[derive(Parser)]
#[command(
    name = "rovlab-sim",
    version,
    about = "Simulate the Kaxan ROV carrying an object (pure core of rovlab)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Print a preset scenario as JSON, every parameter resolved (`preset vehicle NAME`: a
    /// vehicle's parameters, to edit into your own).
    Preset {
        /// paper | paper-noise (the paper's run with sensors, an EKF and lagging thrusters) | vehicle
        #[arg(default_value = "paper")]
        name: String,
        /// With `vehicle`: the vehicle preset (see `rovlab-sim vehicles`).
        target: Option<String>,
        /// The vehicle the run uses: kaxan (the paper's) | bluerov2_heavy
        #[arg(long, default_value = "kaxan")]
        vehicle: String,
        /// pid | mf_hosmc | mf_hosmc_aw | mpc | ampc | open_loop
        #[arg(long, default_value = "pid")]
        controller: String,
        /// text (the paper's text, typos fixed) | authors (the authors' implementation)
        #[arg(long, default_value = "text")]
        variant: String,
    },
    /// Run a scenario file and print its metrics as JSON.
    Run {
        scenario: std::path::PathBuf,
        /// Write the trace as CSV to this file.
        #[arg(long)]
        trace: Option<std::path::PathBuf>,
    },
    /// List the vehicle presets.
    Vehicles,
    /// Run the paper suite and print Table 1.
    Table {
        /// kaxan (the paper's) | bluerov2_heavy
        #[arg(long, default_value = "kaxan")]
        vehicle: String,
        #[arg(long, default_value = "text")]
        variant: String,
        #[arg(long, value_enum, default_value_t = UnitsArg::Si)]
        units: UnitsArg,
        #[arg(long, value_enum, default_value_t = Format::Md)]
        format: Format,
    },
}

#[derive(Clone, Copy, ValueEnum)]
enum UnitsArg {
    Si,
    Paper,
}

#[derive(Clone, Copy, ValueEnum)]
enum Format {
    Md,
    Csv,
}

fn main() -> ExitCode {
    match execute(Cli::parse().command) {
        Ok(()) => ExitCode::SUCCESS,
        Err(message) => {
            eprintln!("rovlab-sim: {message}");
            ExitCode::FAILURE
        }
    }
}

fn execute(command: Command) -> Result<(), String> {
    match command {
        Command::Preset {
            name,
            target,
            vehicle,
            controller,
            variant,
        } if name == "vehicle" => {
            let _ = (vehicle, controller, variant);
            let name = target.ok_or("give the vehicle: rovlab-sim preset vehicle NAME")?;
            let (params, environment) = presets::vehicle(&name).map_err(|e| e.to_string())?;
            let json = serde_json::json!({"vehicle": params, "environment": environment});
            println!(
                "{}",
                serde_json::to_string_pretty(&json).map_err(|e| e.to_string())?
            );
        }
        Command::Preset {
            name,
            vehicle,
            controller,
            variant,
            ..
        } => {
            let scenario =
                presets::preset_on(&name, Some(&controller), Some(&variant), Some(&vehicle))
                    .map_err(|e| e.to_string())?;
            println!(
                "{}",
                serde_json::to_string_pretty(&scenario).map_err(|e| e.to_string())?
            );
        }
        Command::Vehicles => {
            for name in presets::VEHICLES {
                let (params, _) = presets::vehicle(name).map_err(|e| e.to_string())?;
                println!(
                    "{name}\t{} thrusters\t{} kg",
                    params.thrusters.count(),
                    params.mass_kg
                );
            }
        }
        Command::Run { scenario, trace } => {
            let text = std::fs::read_to_string(&scenario)
                .map_err(|e| format!("{}: {e}", scenario.display()))?;
            let scenario = parse_scenario(&text).map_err(|e| format!("invalid scenario: {e}"))?;
            let result =
                rovlab_sim::run(&scenario).map_err(|e| format!("invalid scenario: {e}"))?;
            if let Some(path) = trace {
                std::fs::write(&path, result.trace.to_csv())
                    .map_err(|e| format!("{}: {e}", path.display()))?;
            }
            let mut json = result.metrics.to_json();
            json["outcome"] = serde_json::json!(result.outcome.label());
            println!(
                "{}",
                serde_json::to_string_pretty(&json).map_err(|e| e.to_string())?
            );
        }
        Command::Table {
            vehicle,
            variant,
            units,
            format,
        } => {
            let suite = presets::suite_on("paper", Some(&variant), Some(&vehicle))
                .map_err(|e| e.to_string())?;
            let mut results = Vec::new();
            for (label, scenario) in &suite {
                let result = rovlab_sim::run(scenario).map_err(|e| format!("{label}: {e}"))?;
                if let Outcome::Cancelled { .. } = result.outcome {
                    return Err(format!("{label}: cancelled"));
                }
                results.push((label.clone(), result.metrics));
            }
            let columns: Vec<_> = results.iter().map(|(l, m)| (l.clone(), m)).collect();
            let units = match units {
                UnitsArg::Si => Units::Si,
                UnitsArg::Paper => Units::Paper,
            };
            let table = comparison_table(&columns, units);
            match format {
                Format::Md => print!("{}", table.to_markdown()),
                Format::Csv => print!("{}", table.to_csv()),
            }
        }
    }
    Ok(())
}
