"""The command-line tools: launch, eval, echo, record, render, failures, swap, make-instances, view."""
