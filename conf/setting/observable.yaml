# The dynamics parameter alpha is observed online; policies condition on it.
name: observable
