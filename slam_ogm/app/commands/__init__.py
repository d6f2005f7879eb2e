"""The `slam-ogm` sub-commands, one module each: `execute(args) -> int` takes the parsed options,
calls the API, writes files and prints a summary. `cli.main` imports the module of the command that
runs, and none of them imports `cli`."""
