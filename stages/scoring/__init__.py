"""The demo only: the `dlpose demo` command and the stages that score the pipeline's figures
against the simulator's truth."""
