# Hydra's own messages: warnings only.
version: 1
formatters:
  simple:
    format: "[%(asctime)s hydra] %(message)s"
handlers:
  console:
    class: logging.StreamHandler
    formatter: simple
    stream: ext://sys.stderr
root:
  level: WARNING
  handlers: [console]
disable_existing_loggers: false
