"""One module per `caliper-cell` sub-command."""
