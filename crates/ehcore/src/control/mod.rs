//! Control: the law interface ([`law`]) and the laws and estimators that fill it.

pub mod backstepping;
pub mod dob;
pub mod law;
pub mod levant;
pub mod pid;
