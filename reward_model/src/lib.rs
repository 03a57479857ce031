//! rprm
