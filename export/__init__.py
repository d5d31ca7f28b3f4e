"""Training and conversion of reeffield's models (torch). Never imported by the runtime."""
