fn main() {
    print!("{}", fkd_sim::report::physics_report(&fkd_sim::SimParams::default_car()));
}
