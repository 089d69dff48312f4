//! Drawing a figure on the client from a fetched trace, for servers without the figure routes.
//! The marks (pickup time, thrust limits) come from `rovlab_plots::scenario_marks`, as on the server.

use rovlab_plots::RunSeries;

use crate::trace::Trace;

/// A run's trace as plot input, labelled (and so coloured) by its controller.
pub fn run_series(label: &str, trace: Trace) -> RunSeries {
    RunSeries {
        label: label.to_owned(),
        columns: trace.columns,
        series: Vec::new(),
    }
}
