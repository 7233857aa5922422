"""The bus layer: messages, key-expressions, the service runtime, Rerun recording, the
Zenoh configuration, security and the service registry. Imports the layers below it
(``lap_common.core``, ``lap_common.robot``), never a service or a tool."""

import os as _os

# The services write their .rrd files without rerun's footer (measured choice, see
# recording.open_recording), and rerun warns about that on every file it opens ("will
# significantly hurt random-access performance"): a warning each service would print at
# start for a documented decision. rerun reads its log filter once, when it is imported,
# and every LAP module that uses rerun is in this package, so the filter is set here; a
# RUST_LOG of the user's own is kept as it is.
_os.environ.setdefault("RUST_LOG", "warn,re_log_encoding::rrd::file_sink=error")
