"""The actor's commands, each a module with ``build_parser()`` and ``main(argv)`` (``deploy.cli`` dispatches to them).

| command             | module                   | what                                                    |
|---------------------|--------------------------|---------------------------------------------------------|
| ``dcmotor actor``   | ``actor.commands.hardware`` | the hardware actor: the cart's serial port at 50 Hz; its courier a process |
| ``dcmotor sim-actor`` | ``actor.commands.sim`` | simulator actors, one process each; the courier a thread  |
| (both)              | ``actor.commands.running`` | the shared flags and checks, and running one actor to its stop |

Flags come from the settings they set where there is one (``LoopSettings``: ``--pace``,
``--episodes-per-snapshot``; ``CourierSettings``: ``--drain-seconds``), each default written
once, in the dataclass (``protocol.commandline.settings_options``). Bad input is one line naming
it, exit status 2; a process stops on SIGINT or SIGTERM (``protocol.commandline.stop_event``).
"""
