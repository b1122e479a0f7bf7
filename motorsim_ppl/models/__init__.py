"""Ready models: the paper's reaching task, its demonstrators, intention hierarchies, toys."""
