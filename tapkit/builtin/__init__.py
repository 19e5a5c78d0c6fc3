"""Weight-free components that ship with tapkit, registered through the plugin hooks."""
