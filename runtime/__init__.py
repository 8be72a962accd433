"""The toolkit every swarm program is built on, and that none of them owns: Zenoh session options
(`runtime.net`), the program block with its signals, entities and bounded close (`runtime.program`),
decoding samples with rate-limited logging of rejects (`runtime.health`), and reading the project's
files (`runtime.files`).  It imports only `shared`; `peers`, `camera_node` and `tools` import it and
not each other (the contracts in `make lint`)."""
