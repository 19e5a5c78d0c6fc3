# tapkit's primary config. Choose a method and run it on the embedded synthetic demo:
#   python -m tapkit +method=surgmotion        (or omnimotion, flow_chain)
# on your own video:
#   python -m tapkit +method=flow_chain data=video data.path=clip.mp4 [data.queries=q.npy]
# Component choices are groups: flow=dis matcher=sift mask=files rigidity=none ...
defaults:
  - tapkit_schema
  - _self_
  - data: demo
  - flow: dis
  - matcher: sift
  - mask: files
  - deformation: realnvp
  - rigidity: kmeans_arap
  - tracker: ???     # set by +method=<name>
  - preset: fast
  - trainer: cpu
  - override hydra/job_logging: tapkit
  - override hydra/hydra_logging: tapkit

seed: 0                 # seeds numpy and torch for preprocessing sampling and training
device: auto            # auto (CUDA when present), cpu, cuda, cuda:1
debug: false            # show Python tracebacks for tapkit errors
progress: true          # progress bars (off when not a terminal)
cache_dir: ${oc.env:TAPKIT_CACHE,'~/.cache/tapkit'}   # preprocessing cache and demo data
allow_custom_targets: false   # allow `<kind>._target_=pkg.Class` outside the registry

# The run dir is named from the choices and overrides (no timestamp), so rerunning the same
# command finds its checkpoints and resumes; a finished run only redoes inference.
hydra:
  output_subdir: null   # <run dir>/.hydra/ is written atomically by tapkit's callback instead
  callbacks:
    save_config:
      _target_: tapkit.hydra_callbacks.SaveConfigAtomically
      subdir: .hydra
  run:
    dir: outputs/${hydra:runtime.choices.method}/${hydra:runtime.choices.data}/${tapkit_run_name:${hydra:job.override_dirname}}
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
    config:
      override_dirname:
        kv_sep: "="
        item_sep: ","
        exclude_keys: [method, debug, progress, device]
