"""One module per `hil` subcommand; each defines a click command named `command`."""
