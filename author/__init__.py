"""The author's side of shiftfeel: the `shiftfeel` command line (`cli`, one module per subcommand in
`commands`), the studio (`studio`), the fit and the studies (`fit`), the rig client over Zenoh (`rig_client`),
and the library modules the commands and the studio share (`setargs`, `maneuver_spec`, `display`, `traces`,
`plots`, and the demo's `demo_rig`, `demo_text`, `demo_compare`). It speaks to rigs only through
`profiles.wire` and never imports the runtime; its modules are imported by path (nothing is re-exported here,
so `shiftfeel` starts without loading JAX).
"""
