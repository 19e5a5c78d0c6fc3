# Log to the console (INFO) and to <run dir>/tapkit.log; quiet third-party chatter.
version: 1
formatters:
  simple:
    format: "[%(asctime)s %(levelname)s] %(message)s"
    datefmt: "%H:%M:%S"
handlers:
  console:
    class: logging.StreamHandler
    formatter: simple
    stream: ext://sys.stderr
  file:
    class: logging.FileHandler
    formatter: simple
    filename: ${hydra.runtime.output_dir}/tapkit.log
root:
  level: INFO
  handlers: [console, file]
loggers:
  lightning: {level: WARNING}
  lightning.pytorch: {level: WARNING}
  matplotlib: {level: WARNING}
  PIL: {level: WARNING}
disable_existing_loggers: false
