"""Subcommands of the ``speechact`` CLI, one module each (``register(subparsers)``)."""

from speechact.driver.commands import (
    bus,
    demo,
    devices,
    eval,
    export,
    generate,
    mock_bus,
    robot,
    say,
    stream,
    train,
)

COMMANDS = (demo, generate, stream, say, train, export, eval, mock_bus, bus, robot, devices)
