"""The bus layer: messages, key-expressions, the service runtime, Rerun recording, the
Zenoh configuration, security and the service registry. Imports the layers below it
(``lap_common.core``, ``lap_common.robot``), never a service or a tool."""
