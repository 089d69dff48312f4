//! `rovlab delete`, `rovlab rename` and `rovlab tag`: each takes a run or an experiment id. The id
//! is tried as a run first, then as an experiment (the two never share an id).

use std::process::ExitCode;

use rovlab_client::{Client, ClientError};

use super::text::print;
use super::{DeleteArgs, RenameArgs, TagArgs};

/// The answer of a call on a run, or, when no run has the id, of the same call on an experiment;
/// when neither exists, one error naming both.
async fn run_or_experiment<R, E>(
    id: &str,
    on_run: impl Future<Output = Result<R, ClientError>>,
    on_experiment: impl FnOnce() -> E,
) -> Result<Result<R, E::Output>, ClientError>
where
    E: Future,
{
    match on_run.await {
        Err(ClientError::NotFound(_)) => Ok(Err(on_experiment().await)),
        answer => answer.map(Ok),
    }
    .map_err(|error| not_found_as_either(error, id))
}

fn not_found_as_either(error: ClientError, id: &str) -> ClientError {
    match error {
        ClientError::NotFound(_) => {
            ClientError::NotFound(format!("no run or experiment has id {id:?}"))
        }
        error => error,
    }
}

/// Deletes runs or experiments, printing what went with each.
pub async fn delete(client: &Client, arguments: DeleteArgs) -> anyhow::Result<ExitCode> {
    for id in &arguments.ids {
        let deleted =
            run_or_experiment(id, client.delete_run(id), || client.delete_experiment(id)).await?;
        let line = match deleted {
            Ok(run) => format!("deleted run {}\n", run.id),
            Err(experiment) => {
                let experiment = experiment.map_err(|error| not_found_as_either(error, id))?;
                format!(
                    "deleted experiment {} and its {} runs\n",
                    experiment.id,
                    experiment.run_ids.len()
                )
            }
        };
        print(&line)?;
    }
    Ok(ExitCode::SUCCESS)
}

/// Renames a run or an experiment.
pub async fn rename(client: &Client, arguments: RenameArgs) -> anyhow::Result<ExitCode> {
    let id = &arguments.id;
    let name = Some(arguments.name.clone());
    let renamed = run_or_experiment(id, client.update_run(id, name.clone(), None), || {
        client.update_experiment(id, name, None)
    })
    .await?;
    let line = match renamed {
        Ok(run) => format!("{}: {}\n", run.id, run.name),
        Err(experiment) => {
            let experiment = experiment.map_err(|error| not_found_as_either(error, id))?;
            format!("{}: {}\n", experiment.id, experiment.name)
        }
    };
    print(&line)?;
    Ok(ExitCode::SUCCESS)
}

/// The tags after `arguments`: the positional tags replace `current`; `--add` and `--remove`
/// change it. Order is kept, duplicates dropped.
fn new_tags(current: &[String], arguments: &TagArgs) -> Vec<String> {
    let base = if arguments.tags.is_empty() && !arguments.clear {
        current
    } else {
        &arguments.tags[..]
    };
    let mut tags: Vec<String> = Vec::new();
    for tag in base.iter().chain(&arguments.add) {
        if !tags.contains(tag) && !arguments.remove.contains(tag) {
            tags.push(tag.clone());
        }
    }
    tags
}

/// Retags a run or an experiment and prints its tags.
pub async fn tag(client: &Client, arguments: TagArgs) -> anyhow::Result<ExitCode> {
    let id = arguments.id.clone();
    let current = match client.run(&id).await {
        Ok(run) => Ok(run.tags),
        Err(ClientError::NotFound(_)) => client
            .experiment(&id)
            .await
            .map(|experiment| experiment.tags)
            .map_err(|error| not_found_as_either(error, &id)),
        Err(error) => Err(error),
    }?;
    let tags = Some(new_tags(&current, &arguments));
    let retagged = run_or_experiment(&id, client.update_run(&id, None, tags.clone()), || {
        client.update_experiment(&id, None, tags)
    })
    .await?;
    let (id, tags) = match retagged {
        Ok(run) => (run.id, run.tags),
        Err(experiment) => {
            let experiment = experiment.map_err(|error| not_found_as_either(error, &id))?;
            (experiment.id, experiment.tags)
        }
    };
    print(&format!("{id}: {}\n", tags.join(", ")))?;
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arguments(tags: &[&str], add: &[&str], remove: &[&str], clear: bool) -> TagArgs {
        let strings = |items: &[&str]| items.iter().map(|s| s.to_string()).collect();
        TagArgs {
            id: "run".into(),
            tags: strings(tags),
            add: strings(add),
            remove: strings(remove),
            clear,
        }
    }

    #[test]
    fn tags_are_replaced_added_to_removed_or_cleared() {
        let current = vec!["a".to_string(), "b".to_string()];
        assert_eq!(
            new_tags(&current, &arguments(&["x"], &[], &[], false)),
            ["x"]
        );
        assert_eq!(
            new_tags(&current, &arguments(&[], &["c", "a"], &["b"], false)),
            ["a", "c"]
        );
        assert!(new_tags(&current, &arguments(&[], &[], &[], true)).is_empty());
        assert_eq!(
            new_tags(&current, &arguments(&[], &["d"], &[], true)),
            ["d"]
        );
    }
}
