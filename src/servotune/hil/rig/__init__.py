"""The virtual rig on UDP: the protocol (:mod:`.protocol`), the server (:mod:`.server`)
and the client (:mod:`.client`); specification in docs/reference/rig-protocol.md."""
